"""The session configuration both programs and the CLI read: one schema (``schema.py``) with
defaults, units, bounds and docs per key, TOML in and out, ``--set key=value`` overrides.

No I/O beyond reading the file it is given; imports numpy only.
"""

from hil_config.schema import Config, ConfigError, from_dict, load, loads

__all__ = ["Config", "ConfigError", "from_dict", "load", "loads"]
