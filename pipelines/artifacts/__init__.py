"""Versioned artifact store: ``ROOT/<stage>/<fingerprint>/`` with a ``manifest.json``.

Layout under the store root::

    ROOT/<stage>/<fp>/               committed artifact: its files + manifest.json (written last)
    ROOT/<stage>/.<fp>.lock          flock(2) lock held by the one writer of <stage>@<fp>
    ROOT/<stage>/.<fp>.partial/      staging; survives a crash so that a rerun resumes
        parts/<key>                  per-shard partial results, each committed atomically
        out/                         the artifact being assembled; renamed to <fp>/ on commit
    ROOT/.digest_cache.json          sha256 of raw input files keyed by (path, size, mtime, inode)

A committed artifact is a final directory holding a valid manifest. The final directory only
ever appears through ``os.rename`` of a fully written, fsynced staging directory whose
manifest was written last, so a crash at any point leaves nothing that looks committed.
Nothing is ever pickled: manifests are JSON, and the store never loads artifact data itself.

Modules: ``fingerprints`` (canonical JSON, fingerprints, name rules), ``digests`` (input
file records and their cache), ``manifest``, ``store`` (reading: ls, resolve, latest,
lineage, verify, tidy), ``writer`` (lock, staging, partials, atomic commit), ``fsutil``
(durable file operations), ``errors``, ``transfer`` (push / pull between stores) and
``remote`` (a remote store's read side: ls, resolve, lineage, verify). Every public name of
the modules before ``transfer`` is importable from here.
"""

from pipelines.artifacts.digests import DIGEST_CACHE_NAME, describe_files
from pipelines.artifacts.errors import (ArtifactError, ArtifactExistsError, ArtifactLockedError,
                                        ArtifactNotFoundError)
from pipelines.artifacts.fingerprints import (FINGERPRINT_LEN, canonical_json, fingerprint,
                                              package_versions, sha256_file)
from pipelines.artifacts.fsutil import atomic_write
from pipelines.artifacts.manifest import MANIFEST_NAME, MANIFEST_VERSION, Manifest
from pipelines.artifacts.store import ArtifactStore
from pipelines.artifacts.writer import ArtifactWriter

__all__ = ["DIGEST_CACHE_NAME", "FINGERPRINT_LEN", "MANIFEST_NAME", "MANIFEST_VERSION",
           "ArtifactError", "ArtifactExistsError", "ArtifactLockedError", "ArtifactNotFoundError",
           "ArtifactStore", "ArtifactWriter", "Manifest", "atomic_write", "canonical_json",
           "describe_files", "fingerprint", "package_versions", "sha256_file"]
