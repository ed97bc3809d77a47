"""robosteer: train the small things that steer a frozen robot foundation policy."""

__version__ = "0.1.0"

from robosteer.envs import register_gym_envs as _register

_register()
