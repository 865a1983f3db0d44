"""Artifacts that travel: push committed artifacts to an fsspec URL (or a folder), pull them back.

A remote store has the local store's layout, so that a pushed artifact can be read in place
(``features.dataset`` opens ``URL/features/<fp>/samples.zarr/<split>``)::

    DEST/<stage>/<fp>/<file>              every file of the artifact at its own path
    DEST/<stage>/<fp>/manifest.json       the local manifest's bytes, written last: a reader
                                          that sees it sees a complete artifact
    DEST/<stage>/.<fp>.digests.json       what push knows the objects hold:
                                          {file: [sha256, size, identity]} (identity: the
                                          ETag / generation / mtime the store reports)
    DEST/.lineage/<stage>/<fp>.json       manifests of ancestors whose files were not pushed

Content-addressed and resumable. A file is identified by its sha256 (the manifest's). Push
sends a file only when the destination does not already hold those bytes: the object is
there with the size and the store identity recorded beside its digest in ``.digests.json``
(one listing, no reads), or, where no record is (a push killed before it wrote the record),
the object is read back and hashed. The record is written every :data:`LEDGER_EVERY` files,
so an interrupted push re-run sends only what is missing; a replaced or damaged object has a
new identity and is sent again. Pull downloads each file into a partial of the local writer
keyed by its sha256 (a rerun keeps those already verified), checks size and sha256 on
arrival (a damaged object is a one-line error naming it; nothing is committed), and commits
the artifact under the source manifest, byte for byte, so fingerprints and
``pipelines verify`` are those of the source.

The read side of a remote store (list, resolve, lineage, verify) is
``pipelines.artifacts.remote``; this module writes (push) and copies back (pull).
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

from pipelines.artifacts.errors import ArtifactError, ArtifactNotFoundError
from pipelines.artifacts.manifest import MANIFEST_NAME, Manifest
from pipelines.artifacts.remote import LINEAGE_DIR, RemoteStore, identity, run_all
from pipelines.artifacts.store import ArtifactStore
from womd_curation import storage

LEDGER_EVERY = 32  # files sent between two writes of the digest record
_IN_MEMORY = 256 * 2**20  # files up to this size are read once for hashing and sending


@dataclass
class TransferReport:
    """What a push or pull did. ``sent``/``bytes``: files and bytes transferred;
    ``skipped``: files already at the destination with the same digest; ``checked``: of
    those, files read back and hashed because no digest record covered them."""

    artifacts: list[str] = field(default_factory=list)
    unchanged: list[str] = field(default_factory=list)
    lineage_only: list[str] = field(default_factory=list)
    sent: int = 0
    bytes: int = 0
    skipped: int = 0
    checked: int = 0

    def line(self) -> str:
        return (f"{len(self.artifacts)} artifact(s) transferred, {len(self.unchanged)} already "
                f"there; {self.sent} file(s) sent ({self.bytes / 1e6:.1f} MB), {self.skipped} "
                f"already at the destination ({self.checked} read back to check)")


def newest_chain(store: ArtifactStore, order: Iterable[str]) -> list[Manifest]:
    """The newest artifact of the last stage of ``order`` that the store holds, and every
    ancestor of it that is committed (the newest evaluate covers the whole chain)."""
    for stage in reversed(list(order)):
        m = store.latest(stage)
        if m is not None:
            return [m] + [p for _, _, p in store.lineage(m) if p is not None]
    raise ArtifactNotFoundError(f"no committed artifacts in {store.root}")


def _upstream_first(manifests: list[Manifest]) -> list[Manifest]:
    by_ref = {m.ref: m for m in manifests}
    out: list[Manifest] = []
    done: set[str] = set()

    def visit(m: Manifest) -> None:
        if m.ref in done:
            return
        done.add(m.ref)
        for key, fp in sorted(m.input_refs().items()):
            parent = by_ref.get(f"{key.split('.', 1)[0]}@{fp}")
            if parent is not None:
                visit(parent)
        out.append(m)

    for m in manifests:
        visit(m)
    return out


# ------------------------------------------------------------------------------------ push


def _read_local(path: str, want: dict[str, Any], ref: str, rel: str) -> tuple[bytes | None, str]:
    """(the bytes, or None for a large file; md5 hex) after checking the local copy's sha256."""
    sha, md5 = hashlib.sha256(), hashlib.md5(usedforsecurity=False)
    keep = want["size"] <= _IN_MEMORY
    parts = []
    with open(path, "rb") as f:
        while block := f.read(8 * 2**20):
            sha.update(block)
            md5.update(block)
            if keep:
                parts.append(block)
    if sha.hexdigest() != want["sha256"]:
        raise ArtifactError(f"{ref}: local file {rel} does not match its manifest (run "
                            f"`pipelines verify {ref}`); not pushed")
    return (b"".join(parts) if keep else None), md5.hexdigest()


class _Ledger:
    """The destination's record of its objects' digests for one artifact."""

    def __init__(self, remote: RemoteStore, stage: str, fp: str) -> None:
        self.remote, self.key = remote, remote.key(stage, f".{fp}.digests.json")
        self.lock = threading.Lock()
        self.unsaved = 0
        try:
            self.entries = json.loads(remote.fs.cat_file(self.key))
        except Exception:  # noqa: BLE001 - absent or unreadable: nothing is known
            self.entries = {}

    def add(self, rel: str, sha: str, size: int, ident: str | None) -> None:
        with self.lock:
            self.entries[rel] = [sha, size, ident]
            self.unsaved += 1
            due = self.unsaved >= LEDGER_EVERY
        if due:
            self.save()

    def save(self) -> None:
        with self.lock:
            data = json.dumps(self.entries, sort_keys=True).encode()
            self.unsaved = 0
        self.remote.fs.pipe_file(self.key, data)


def push(store: ArtifactStore, dest: str, manifests: list[Manifest], *, force: bool = False,
         on_file: Callable[[str], None] | None = None) -> TransferReport:
    """Copy committed artifacts (upstream first) and the manifests of their lineage to
    ``dest`` (see the module docstring). ``on_file(rel)`` is called after each file is sent."""
    remote = RemoteStore(dest)
    report = TransferReport()
    pushed = {m.ref for m in manifests}
    for m in _upstream_first(manifests):
        if _push_one(store, remote, m, force, report, on_file):
            report.artifacts.append(m.ref)
        else:
            report.unchanged.append(m.ref)
    for m in manifests:
        for stage, fp, parent in store.lineage(m):
            ref = f"{stage}@{fp}"
            if ref in pushed or parent is None or ref in report.lineage_only:
                continue
            if not remote.exists(stage, fp):
                remote.fs.pipe_file(remote.key(LINEAGE_DIR, stage, f"{fp}.json"),
                                    parent.to_json().encode())
                report.lineage_only.append(ref)
    return report


def _push_one(store: ArtifactStore, remote: RemoteStore, m: Manifest, force: bool,
              report: TransferReport, on_file: Callable[[str], None] | None) -> bool:
    """Push one artifact; False when the destination already held all of it."""
    fs, base = remote.fs, remote.key(m.stage, m.fingerprint)
    mkey = f"{base}/{MANIFEST_NAME}"
    fs.invalidate_cache()
    if fs.exists(mkey):
        there = remote.load_manifest(m.stage, m.fingerprint)
        if there.files_digest != m.files_digest:
            if not force:
                raise ArtifactError(f"{storage.redact(remote.url)} already holds {m.ref} with "
                                    f"other file bytes (built on another machine?); push "
                                    f"--force replaces it")
            fs.rm_file(mkey)  # a reader sees no artifact while it is replaced
    try:
        listed = {k[len(base) + 1:]: v for k, v in fs.find(base, detail=True).items()}
    except FileNotFoundError:
        listed = {}
    ledger = _Ledger(remote, m.stage, m.fingerprint)
    local = store.path(m.stage, m.fingerprint)
    todo = []
    for rel, want in sorted(m.files.items()):
        info = listed.get(rel)
        if info is not None and int(info.get("size") or -1) == want["size"]:
            ident = identity(remote.url, info)
            if ident is not None and ledger.entries.get(rel) == [want["sha256"], want["size"],
                                                                 ident]:
                report.skipped += 1
                continue
        todo.append((rel, want, info))
    sent_any = [False]

    def one(item) -> None:
        rel, want, info = item
        key = f"{base}/{rel}"
        if info is not None and int(info.get("size") or -1) == want["size"]:
            if hashlib.sha256(fs.cat_file(key)).hexdigest() == want["sha256"]:
                ledger.add(rel, want["sha256"], want["size"], identity(remote.url, info))
                with ledger.lock:
                    report.skipped += 1
                    report.checked += 1
                return
        data, md5 = _read_local(str(local / rel), want, m.ref, rel)
        if data is not None:
            fs.pipe_file(key, data)
        else:
            fs.put_file(str(local / rel), key)
        got = fs.info(key)
        etag = str(got.get("ETag") or "").strip('"')
        if int(got.get("size") or -1) != want["size"] or (etag and "-" not in etag
                                                          and storage.scheme(remote.url) in
                                                          ("s3", "s3a") and etag != md5):
            raise ArtifactError(f"{storage.redact(remote.url)}/{m.stage}/{m.fingerprint}/{rel}: "
                                f"the stored object differs from what was sent (size "
                                f"{got.get('size')}, ETag {etag})")
        ledger.add(rel, want["sha256"], want["size"], identity(remote.url, got))
        with ledger.lock:
            report.sent += 1
            report.bytes += want["size"]
            sent_any[0] = True
        if on_file is not None:
            on_file(rel)

    try:
        run_all(one, todo)
    finally:
        if ledger.unsaved:
            ledger.save()
    if sent_any[0] or not fs.exists(mkey):
        fs.pipe_file(mkey, (local / MANIFEST_NAME).read_bytes())  # last: now it is complete
        return True
    return False


# ------------------------------------------------------------------------------------ pull


def pull(store: ArtifactStore, src: str, ref: str, *, with_upstream: bool = False,
         force: bool = False) -> TransferReport:
    """Bring ``ref`` (and, with ``with_upstream``, every ancestor held at ``src``) into the
    local store, each verified file by file; returns what was done. Ancestors known at
    ``src`` only by their manifest are listed in ``report.lineage_only``."""
    remote = RemoteStore(src)
    top = remote.resolve(ref)
    targets = [top]
    report = TransferReport()
    if with_upstream:
        for stage, fp, parent in remote.lineage(top):
            if parent is not None and remote.exists(stage, fp):
                targets.append(parent)
            else:
                report.lineage_only.append(f"{stage}@{fp}")
    for m in _upstream_first(targets):
        if _pull_one(store, remote, m, force, report):
            report.artifacts.append(m.ref)
        else:
            report.unchanged.append(m.ref)
    return report


def _pull_one(store: ArtifactStore, remote: RemoteStore, m: Manifest, force: bool,
              report: TransferReport) -> bool:
    if store.exists(m.stage, m.fingerprint):
        here = store.load_manifest(m.stage, m.fingerprint)
        if here.files_digest == m.files_digest:
            report.skipped += len(m.files)
            return False
        if not force:
            raise ArtifactError(f"the local store already holds {m.ref} with other file bytes "
                                f"(built on another machine?); pull --force replaces it")
    base = remote.key(m.stage, m.fingerprint)
    with store.writer(m.stage, m.fingerprint, force=force) as w:
        if w.existing is not None and not force:
            return False
        digests = sorted({f["sha256"]: f for f in m.files.values()}.items())
        todo = [(sha, f, next(r for r, x in sorted(m.files.items()) if x["sha256"] == sha))
                for sha, f in digests if not w.has_partial(sha)]
        report.skipped += len(digests) - len(todo)
        lock = threading.Lock()

        def one(item) -> None:
            sha, want, rel = item
            url = f"{storage.redact(remote.url)}/{m.stage}/{m.fingerprint}/{rel}"

            def fetch(tmp) -> None:
                try:
                    remote.fs.get_file(f"{base}/{rel}", str(tmp))
                except Exception as e:  # noqa: BLE001
                    raise ArtifactError(f"{url}: {storage.describe_error(e)}") from None
                size = os.path.getsize(tmp)
                with open(tmp, "rb") as f:
                    got = hashlib.file_digest(f, "sha256").hexdigest()
                if size != want["size"] or got != sha:
                    raise ArtifactError(f"{url}: corrupt object: {size} bytes with sha256 "
                                        f"{got[:12]}..., the manifest says {want['size']} bytes "
                                        f"with {sha[:12]}...; not pulled")

            w.commit_partial(sha, fetch)
            with lock:
                report.sent += 1
                report.bytes += want["size"]

        run_all(one, todo)
        for rel, want in sorted(m.files.items()):
            w.link_partial(want["sha256"], rel)
        w.commit_copy(m)
    return True


__all__ = ["LINEAGE_DIR", "RemoteStore", "TransferReport", "newest_chain", "pull", "push"]
