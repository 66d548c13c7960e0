"""The exception tree of the companion stack."""


class CompanionError(Exception):
    """Base of every error this project raises on purpose."""


class ConfigError(CompanionError):
    """A scenario file or command-line value is malformed or out of range."""


class PlanningError(CompanionError):
    """The planner could not produce a certified plan (QP infeasible or not converged)."""


class LinkError(CompanionError):
    """The vehicle link is silent, refuses a command, or the URL is unusable."""


class TransportError(CompanionError):
    """The Zenoh transport could not be opened or failed while running."""
