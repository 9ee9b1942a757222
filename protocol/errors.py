"""The one exception the protocol raises on bad input."""


class ProtocolError(ValueError):
    """A message that cannot be accepted; ``str(err)`` is the reason, one line."""
