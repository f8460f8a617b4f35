"""Exception types of cert_mppi_ros. Each subclasses a built-in so callers can catch either."""


class CertMppiError(Exception):
    """Base class of every error raised by cert_mppi_ros."""


class ConfigError(CertMppiError, ValueError):
    """A parameter or configuration value is invalid (the message names the field and the value)."""


class ShapeError(CertMppiError, ValueError):
    """An array has the wrong shape (the message gives the expected and the actual shape)."""


class NonFiniteError(CertMppiError, ValueError):
    """An array that must be finite holds NaN or inf."""


class DatasetError(CertMppiError, ValueError):
    """A dataset on disk is missing, incomplete, corrupt or does not match its manifest."""


class PathError(CertMppiError, ValueError):
    """A reference path or waypoint file is malformed."""


class ArtifactError(CertMppiError, ValueError):
    """A model, weight or certificate file is corrupt, tampered with or does not match its partner."""
