"""Helpers shared by the decision tests."""

from __future__ import annotations

import dataclasses

from worldsim.decision import DecisionContext


def under_rule(ctx: DecisionContext, reconnect: str) -> DecisionContext:
    """The same decision with the expert's reconnect rule set to ``reconnect``."""
    return dataclasses.replace(ctx, cfg=dataclasses.replace(ctx.cfg, reconnect=reconnect))
