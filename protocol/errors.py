"""The one exception the protocol raises on bad input."""

MAX_REASON = 300  # characters: a reason quotes what came, which may be anything


class ProtocolError(ValueError):
    """A message that cannot be accepted; ``str(err)`` is the reason, one line, at most
    ``MAX_REASON`` characters (what it quotes of a message is cut short)."""

    def __init__(self, reason: str) -> None:
        reason = " ".join(str(reason).split())
        if len(reason) > MAX_REASON:
            reason = reason[:MAX_REASON - 3] + "..."
        super().__init__(reason)
