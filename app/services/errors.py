"""What a service refuses, by kind, without HTTP: the web layer maps each kind to one status in
one place (``app.main``), the CLI to exit code 2 with the message as its one line."""

from __future__ import annotations


class ServiceError(ValueError):
    """A request a service refuses; ``str(e)`` is the message for the user."""

    status = 422  # the web layer's answer for this kind (kept here so one table rules)

    @property
    def detail(self) -> str:
        return str(self)


class NotFound(ServiceError):
    status = 404


class Conflict(ServiceError):
    """Allowed in general, not in the state things are in now (or a duplicate)."""

    status = 409


class Invalid(ServiceError):
    status = 422


class Failed(ServiceError):
    """The request was right but the work failed on our side (a bug, a full disk): nothing was
    delivered or kept, and the failure is recorded."""

    status = 500


class Forbidden(ServiceError):
    """The request is understood but this user may not make it (not a member of the study,
    a role too low for it, or published data, which nobody may change)."""

    status = 403
