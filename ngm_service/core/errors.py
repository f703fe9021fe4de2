"""Domain exceptions. They know nothing of wire error codes (transport maps them)."""


class NgmServiceError(Exception):
    """Base of every error the service raises on purpose."""


class InvalidInput(NgmServiceError):
    """A request's content is unusable (names the field and the reason)."""


class UnknownKeyframe(NgmServiceError):
    """A keyframe id that the map does not hold."""


class Conflict(NgmServiceError):
    """A request contradicts stored state (e.g. a reused id with different content)."""


class NotReady(NgmServiceError):
    """The map cannot answer yet (e.g. no keyframe has arrived)."""


class Overloaded(NgmServiceError):
    """A bounded queue is full; retry later."""


class DeadlineExceeded(NgmServiceError):
    """A request's deadline passed before it ran."""


class IncompatibleState(NgmServiceError):
    """Stored state (e.g. a checkpoint) that the current settings cannot load."""


class StorageFailed(NgmServiceError):
    """The data dir could not make a request durable (disk full, I/O error): nothing of it
    was stored or acknowledged; the map and its queries go on, retry once space is back."""
