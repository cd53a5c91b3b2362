"""The one error of a bad configuration value."""


class ConfigError(ValueError):
    """A configuration value is invalid; the message names the field."""
