"""swarm: the distributed runtime (messages, world node, robot nodes) and the CLI."""

__version__ = "0.1.0"
