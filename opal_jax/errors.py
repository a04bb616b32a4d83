"""Exceptions raised on bad input. One type per kind of mistake, each message naming the
file, the field and the offending index where there is one."""


class OpalError(Exception):
    """Base class of every error opal_jax raises on purpose."""


class DatasetError(OpalError, ValueError):
    """A dataset file or array is unusable: missing key, wrong shape/dtype, NaN, empty, ..."""

    def __init__(self, message: str, *, source: str | None = None, field: str | None = None,
                 index: int | None = None):
        parts = []
        if source:
            parts.append(f"{source}")
        if field:
            parts.append(f"field '{field}'")
        if index is not None:
            parts.append(f"index {index}")
        prefix = ": ".join([", ".join(parts)]) + ": " if parts else ""
        super().__init__(prefix + message)
        self.source, self.field, self.index = source, field, index


class ConfigError(OpalError, ValueError):
    """A configuration value is invalid or inconsistent with the data."""


class CheckpointError(OpalError, RuntimeError):
    """A checkpoint cannot be restored into the requested run."""
