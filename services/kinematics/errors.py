"""The kinematics errors: one base class, so callers can tell a bad input from a pose the arm cannot take."""

from __future__ import annotations

from services.common.errors import M2RError


class KinematicsError(M2RError):
    """Base of every error the kinematics package raises on purpose; the message names what was wrong."""


class KinematicsInputError(KinematicsError, ValueError):
    """An input has the wrong shape or type, or holds NaN/inf; the message names the input.

    Also a ValueError, so generic input-checking code that catches ValueError keeps working.
    """


class UnreachablePoseError(KinematicsError):
    """The pose lies outside the arm's workspace; the message gives the distance against the reach."""


class SingularPoseError(KinematicsError):
    """The pose can only be taken in a singular configuration (wrist, shoulder or elbow); the message says
    which. There the joint solution is not unique (a continuum) or not locally invertible."""
