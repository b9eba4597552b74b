"""The deadline policy of a plan: how long its search may run so that the reply is still in time.

Time budget: ``min(options.budget_ms from receipt, the call's deadline)``, less a reserve for the
winner's flow decode and the reply: a tenth of the call's time (capped), or 1.5x what that tail
took in recent plans of the same planner when more (at most half the call), so a slow or loaded
device stops its search early enough to still answer. The planner stops at an iteration
boundary near it and returns its best plan so far (``iterations_done < iterations_requested``).
"""

from __future__ import annotations

import math
import time

from ..planning.types import Deadline

__all__ = ["call_deadline", "planner_deadline", "ReplyTail"]

# Reserve of the call's time for the winner's decode and the reply: 10 %, at most 50 ms.
_RESERVE_FRACTION, _RESERVE_MAX_S = 0.1, 0.05
# ... or this multiple of the measured tail (flow decode + packing + hand-off): the slowest recent
# one, decaying toward faster ones with weight _TAIL_EMA.
_TAIL_MARGIN, _TAIL_EMA = 1.5, 0.3


def call_deadline(context) -> float | None:
    """The call's deadline on the monotonic clock, or None without one."""
    remaining = context.time_remaining()
    if remaining is None or not math.isfinite(remaining) or remaining > 1e8:
        return None
    return time.monotonic() + remaining


def planner_deadline(received: float, call_deadline: float | None, budget_s: float | None,
                     tail_s: float = 0.0) -> Deadline:
    """The planner's anytime deadline (monotonic): the request's budget from receipt, bounded by the
    call's deadline less the reply reserve; ``tail_s`` = the recent search-end-to-reply time.

    end = min(received + budget, call_deadline - max(min(cap, 0.1 span), min(1.5 tail, 0.5 span)))
    """
    ends = []
    if budget_s is not None:
        ends.append(received + budget_s)
    if call_deadline is not None:
        span = max(0.0, call_deadline - received)
        reserve = max(min(_RESERVE_MAX_S, _RESERVE_FRACTION * span), min(_TAIL_MARGIN * tail_s, 0.5 * span))
        ends.append(call_deadline - reserve)
    return Deadline(None) if not ends else Deadline(at=min(ends))


class ReplyTail:
    """Per planner kind, the time from a search's end to its reply (the winner's decode, then
    packing): it rises at once and decays slowly, so one slow tail (a loaded device) protects the
    next call."""

    def __init__(self):
        self._seconds: dict[str, float] = {}

    def get(self, kind: str) -> float:
        return self._seconds.get(kind, 0.0)

    def observe(self, kind: str, tail: float) -> None:
        prev = self._seconds.get(kind)
        self._seconds[kind] = tail if prev is None or tail > prev else prev + _TAIL_EMA * (tail - prev)
