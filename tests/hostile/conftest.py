"""The integration suite's rig fixtures, for the hostile inputs that a running daemon gets."""

from ..integration.conftest import channel, rig_factory  # noqa: F401
