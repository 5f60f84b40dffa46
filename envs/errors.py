"""Errors raised at the boundary of the domains (``envs`` does not import ``droid_rl``)."""


class EnvInputError(ValueError):
    """Bad input to a domain: the message names the field and the expected form."""
