"""One exception base for m2r, so callers can catch the project's own errors and nothing else."""


class M2RError(Exception):
    """Base of every error m2r raises on purpose; the message names what was wrong."""


class ConfigError(M2RError):
    """A configuration file or flag has an unknown key, a wrong type or an out-of-range value."""


class WireError(M2RError):
    """A message on the wire could not be decoded or breaks the contract (schema, size, header).

    `reason` is a short stable word ("oversized", "undecodable", ...) used as the name of the counter.
    """

    def __init__(self, message: str, reason: str = "invalid") -> None:
        super().__init__(message)
        self.reason = reason
