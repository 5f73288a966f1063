"""One exception root for the whole appliance, with a subclass per layer.

Errors carry the context a maintenance engineer needs to act: the file, the key, the backend, the
errno. Catch ``GangueError`` at the service boundary; catch a subclass where you can recover.
"""

from __future__ import annotations

from collections.abc import Sequence


class GangueError(Exception):
    """Root of every error the appliance raises on purpose."""


class ConfigError(GangueError):
    """A configuration file is missing, unreadable or holds a bad value.

    ``key`` is the dotted path to the offending key (``plc.modbus.port``), empty for the whole file.
    ``errors`` holds every error found in the file (this one alone, or those ``combine`` joined), so a
    maintenance engineer fixes them in one pass.
    """

    def __init__(self, file: str, key: str, message: str, *, errors: Sequence[ConfigError] = ()) -> None:
        self.file = file
        self.key = key
        self.message = message
        self.errors: tuple[ConfigError, ...] = tuple(errors) or (self,)
        if errors:
            lines = "".join(f"\n  {e.key}: {e.message}" if e.key else f"\n  {e.message}" for e in errors)
            super().__init__(f"{file}: {message}:{lines}")
        else:
            where = f"{file}: {key}" if key else file
            super().__init__(f"{where}: {message}")

    @classmethod
    def combine(cls, errors: Sequence[ConfigError]) -> ConfigError:
        """One error for all of ``errors`` (of one file): the error itself when it is alone, otherwise one
        whose text lists them, one line each, key path first."""
        if not errors:
            raise ValueError("ConfigError.combine needs at least one error")
        if len(errors) == 1:
            return errors[0]
        first = errors[0]
        return cls(first.file, "", f"{len(errors)} configuration errors", errors=errors)


class CalibrationError(GangueError):
    """A calibration file is missing or invalid, or a calibration cannot be computed."""

    def __init__(self, file: str, message: str) -> None:
        self.file = file
        self.message = message
        super().__init__(f"{file}: {message}" if file else message)


class RecognitionInputError(GangueError):
    """A recognition pair in the spool is malformed (bad JSON, missing image, bad values)."""

    def __init__(self, target_id: str, message: str) -> None:
        self.target_id = target_id
        self.message = message
        super().__init__(f"recognition target {target_id!r}: {message}")


class UnknownBackendError(GangueError, LookupError):
    """A backend name is not registered; the message lists the valid names."""

    def __init__(self, kind: str, name: str, valid: list[str]) -> None:
        self.kind = kind
        self.name = name
        self.valid = valid
        super().__init__(f"unknown {kind} backend {name!r}; valid names: {', '.join(sorted(valid))}")


class DriverError(GangueError):
    """A device driver failed. ``errno`` is set where the OS or the peer gave one."""

    def __init__(self, message: str, *, backend: str = "", errno: int | None = None) -> None:
        self.backend = backend
        self.errno = errno
        prefix = f"[{backend}] " if backend else ""
        suffix = f" (errno {errno})" if errno is not None else ""
        super().__init__(f"{prefix}{message}{suffix}")


class BackendUnavailableError(DriverError):
    """A backend's SDK or system package is not installed."""


class CameraError(DriverError):
    """Camera failure."""


class CameraNotFoundError(CameraError):
    """No camera answers at the configured address or path."""


class CameraTimeoutError(CameraError):
    """No frame arrived within the grab timeout."""


class CameraDisconnectedError(CameraError):
    """The camera went away mid-run; the driver may reconnect."""


class EncoderError(DriverError):
    """Encoder source failure."""


class EncoderStaleError(EncoderError):
    """No fresh encoder sample: the link is dead (a stopped belt still gives fresh samples)."""


class PlcError(DriverError):
    """PLC link failure."""


class PlcConnectionError(PlcError):
    """The PLC cannot be reached or dropped the connection."""


class PlcProtocolError(PlcError):
    """The PLC answered with an exception response or an unexpected value."""


class LocatorError(GangueError):
    """A matching backend is misconfigured or its models are missing (not a per-target miss)."""
