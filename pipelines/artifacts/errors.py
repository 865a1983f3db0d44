"""The store's exceptions: each ``str()`` is a one-line message naming the path."""

class ArtifactError(Exception):
    """A problem with the artifact store; ``str()`` is a one-line message naming the path."""


class ArtifactNotFoundError(ArtifactError):
    """No committed artifact matches a reference."""


class ArtifactLockedError(ArtifactError):
    """Another process holds the write lock of the same stage@fingerprint (``wait=False``)."""


class ArtifactExistsError(ArtifactError):
    """Commit over an already committed artifact without ``force``."""
