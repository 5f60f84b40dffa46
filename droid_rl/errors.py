"""droid-rl's own error types, raised at the boundary of the public API."""


class DroidInputError(ValueError):
    """Bad input to droid-rl: the message names the field and the expected form."""


class DemonstrationError(DroidInputError):
    """Demonstration data that does not follow the schema of ``docs/schema.md``."""


class CheckpointError(DroidInputError):
    """A checkpoint or saved model that is missing, corrupt or of the wrong form."""


class ConfigError(DroidInputError):
    """A configuration value (method name, hyperparameter, recipe flag) out of its allowed set."""


class RemovedArgumentError(ConfigError, TypeError):
    """A keyword argument that an earlier droid-rl accepted and this one no longer does.

    The message names the keyword and what replaced it (see ``CHANGELOG.md``). It is a
    :class:`ConfigError`, like every bad argument droid-rl refuses, and also a ``TypeError``,
    which is what Python raises for an unexpected keyword: code that caught the bare
    ``TypeError`` of the removed keyword still catches this one.
    """
