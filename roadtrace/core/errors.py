"""One base for roadtrace's input errors: a ``ValueError`` that knows the offending field.

``RoadtraceError(field, message)`` reads ``"<field>: <message>"`` and carries ``.field`` (the
name of the offending field, key or file); the servicers map it to a gRPC field from
``.field``, never by splitting the message again.  ``RoadtraceError(message)`` (one argument,
the older spelling of many raise sites) takes the field from the text before the first
``": "`` once, here, or ``None`` when there is none.

The classes used by more than one stage are defined here and re-exported where they are
used: ``FrameError`` (labeler.frame), ``ConfigError`` (labeler.config, service.config,
predictor and export), ``InputError`` (service.codec, which adds the gRPC status code).
"""
from __future__ import annotations


class RoadtraceError(ValueError):
    """Bad input; ``.field`` names what is wrong (``None`` when no field applies)."""

    def __init__(self, field_or_message: str, message: str | None = None, *, field: str | None = None):
        if message is not None:  # (field, message)
            field = field_or_message
            text = f"{field}: {message}" if field else message
        else:
            text = str(field_or_message)
            if field is None:
                head, sep, _ = text.partition(": ")
                field = head if sep and head else None
        super().__init__(text)
        self.field = field

    def __reduce__(self):  # pickle (worker processes): rebuild from the text and field
        return (_rebuild, (type(self), str(self), self.field))

    def reason(self) -> str:
        """The message without its leading ``"<field>: "``."""
        text = str(self)
        if self.field and text.startswith(self.field + ": "):
            return text[len(self.field) + 2:]
        return text


def _rebuild(cls, text: str, field: str | None):
    err = cls.__new__(cls)
    ValueError.__init__(err, text)
    err.field = field
    return err


class FrameError(RoadtraceError):
    """A frame's data (scan, poses, calibration, image, origin) is malformed."""


class ConfigError(RoadtraceError):
    """A configuration value is unknown, of the wrong type, or out of range."""


class InputError(RoadtraceError):
    """Malformed input over the wire; ``str(e)`` is ``"<field>: <what is wrong>"``.

    ``status`` names the gRPC status code (``grpc.StatusCode[status]``; core does not import
    grpc): INVALID_ARGUMENT here, other codes in the service's subclasses."""

    status = "INVALID_ARGUMENT"

    def __init__(self, field: str, message: str | None = None):
        if message is None:
            super().__init__(field)
        else:
            super().__init__(field, message)
