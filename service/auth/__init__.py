"""API keys, roles and the one table of which role may call which route."""
