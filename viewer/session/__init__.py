"""One browser tab of the viewer (ClientSession), split into its parts: see client.py."""

from viewer.session.client import ClientSession
from viewer.session.common import UpdateTiming, has_full_future, multi_mode_key, observed_steps

__all__ = ["ClientSession", "UpdateTiming", "has_full_future", "multi_mode_key", "observed_steps"]
