"""The shipped scenarios (TOML files here) and ``python -m deploy.scenarios``: the generator."""
