"""Service runtime: the base class of every service process (base.py), config files
(config.py), the supervisor behind ``appliance up`` / ``appliance replay`` (supervisor.py),
the offline replay pipeline (pipeline.py) and bus helpers for tests/tools (testing.py)."""
