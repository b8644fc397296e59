"""A sender's rising message sequence, checked the same way by every service that counts it (pure).

A ``seq`` must rise, and may not run further ahead of the last one accepted than the
sender could have sent since: ``SEQ_SLACK`` plus ``SEQ_RATE_HZ`` a second. Without
the bound, one forged message with a huge ``seq`` and a copied sender identity would
make every later message of the real sender look like a replay, for good.
"""

from __future__ import annotations

SEQ_SLACK = 1000  # how far a sender's seq may run ahead of the last one accepted, plus
SEQ_RATE_HZ = 1000.0  # this many a second since it: far above any control rate (with the sim faster than real time)


class SeqTracker:
    """The last accepted ``seq`` of each sender and when; ``problem`` says why a new one is refused."""

    def __init__(self) -> None:
        self._last: dict[str, tuple[int, float]] = {}

    def problem(self, sender: str, seq: int, now_s: float) -> str:
        """"" when ``seq`` may follow the sender's last accepted one, else the reason (nothing is recorded)."""
        prev = self._last.get(sender)
        if prev is None:
            return ""
        last, t_last = prev
        if seq <= last:
            return f"command seq {seq} after {last}: a duplicate or a replay"
        if seq - last > SEQ_SLACK + SEQ_RATE_HZ * max(now_s - t_last, 0.0):
            return f"command seq {seq} jumps {seq - last} past {last}: more than its sender can have sent since"
        return ""

    def accept(self, sender: str, seq: int, now_s: float) -> None:
        self._last[sender] = (seq, now_s)
