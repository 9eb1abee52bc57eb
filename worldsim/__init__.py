"""worldsim: the pure multi-robot exploration simulator.

Maps, lidar sensing, belief maps, frontier and regular goals, planning, motion, the
communication graph, forward prediction, the episode engine, metrics and baselines.
It imports neither Zenoh nor Rerun: transports and viewers are adapters at the rim.
"""

from worldsim.errors import InputError

__all__ = ["InputError"]
