"""Discovery shim: LeRobot's `register_third_party_plugins()` imports this module by the distribution's
name; importing the real package registers the `rolling_diffusion` policy type."""

import lerobot_rdp  # noqa: F401
