"""Built-in scenarios (the ``*.toml`` files here) and assembling a run's effective
configuration from a scenario, a config file and ``--set`` overrides (``assemble.py``)."""
