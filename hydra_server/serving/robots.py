"""Which robot a call acts for, and whom a stream counts against."""

from __future__ import annotations

from .auth import TokenTable, authenticated_robot
from .status import ROBOT_ID_MAX, PermissionDenied

__all__ = ["RobotAuthorizer"]


class RobotAuthorizer:
    """With bearer tokens (``tokens``), a call acts for its token's robot; without, for the robot
    it claims."""

    def __init__(self, tokens: TokenTable | None):
        self.tokens = tokens

    def authorize(self, claimed: str, context, field: str = "robot_id") -> str:
        """The robot a request acts for: with tokens, its token's robot (a different non-empty
        ``claimed`` id is PERMISSION_DENIED); without, what it claims."""
        if self.tokens is None:
            return claimed
        robot = authenticated_robot(self.tokens, context)
        if robot is None:  # the interceptor lets no such call through; never trust a claim
            raise PermissionDenied("authorization: no valid bearer token")
        if claimed and claimed != robot:
            raise PermissionDenied(f"{field}: {claimed[:ROBOT_ID_MAX]!r} is not the robot this token belongs to")
        return robot

    def client_key(self, context) -> str:
        """Whom a stream counts against: the token's robot, else the peer's address (no port)."""
        robot = authenticated_robot(self.tokens, context)
        if robot is not None:
            return "robot:" + robot
        peer = context.peer() or "?"
        return "peer:" + peer.rsplit(":", 1)[0]
