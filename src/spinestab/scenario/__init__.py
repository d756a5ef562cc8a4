"""TOML scenarios: the key machinery, the tables of the feed-forward and forward problems,
the validated :class:`~spinestab.scenario.document.Scenario`, and building the SI objects
of the core from it."""
