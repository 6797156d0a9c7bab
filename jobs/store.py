"""The artifact store: per-point arrays of each cloud as ``.npy`` files.

Layout under ``DATA_DIR``::

    uploads/<random>.part          an upload being received (same filesystem as
                                   clouds/, so adopting it is a rename)
    clouds/<cloud_id>/input.<fmt>  the file as uploaded
    clouds/<cloud_id>/results/     one .npy per artifact, see ``jobs.artifacts.Artifact``

Results are written as a set: every file goes into a fresh staging directory,
is fsynced, and the directory is renamed to ``results`` in one step, so a
reader sees all of one run's arrays or none (a retried job that crashed while
storing leaves only a staging directory, removed by the next attempt).  One
artefact made later from a stored set (the part-index entry the API makes for a
cloud analysed before the worker stored them) is added to that set by
:meth:`DirectoryStore.add_to_results`: a temporary file in the set, fsynced and
renamed over the artefact's name, so a reader sees the old file or the new one,
never part of one.  Reads
are memory maps: a query touches only the pages it needs, and the OS page
cache is shared by every service process.

``ArtifactStore`` is the interface the service and the worker use;
``DirectoryStore`` is the shared-volume implementation.  An object-store
implementation would keep the same methods (``input_path`` becoming a local
cache of the upload).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import uuid
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Protocol

import numpy as np

from .errors import ArtifactMissing, CloudGone


class ArtifactStore(Protocol):
    def new_upload_path(self) -> Path: ...
    def adopt_upload(self, cloud_id: str, part: Path, fmt: str) -> Path: ...
    def input_path(self, cloud_id: str) -> Path: ...
    def write_results(self, cloud_id: str, arrays: Mapping[str, np.ndarray]) -> None: ...
    def add_to_results(self, cloud_id: str, name: str, make: Callable[[], np.ndarray]) -> bool: ...
    def open_array(self, cloud_id: str, name: str) -> np.ndarray: ...
    def array_path(self, cloud_id: str, name: str) -> Path: ...
    def delete(self, cloud_id: str) -> None: ...
    def check_writable(self) -> None: ...


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _same_dir(fd: int, path: Path) -> bool:
    """Whether ``path`` is still the directory open as ``fd`` (held open, its inode
    cannot be reused by another directory)."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return False
    held = os.fstat(fd)
    return (st.st_dev, st.st_ino) == (held.st_dev, held.st_ino)


class DirectoryStore:
    """Artifacts as files under one directory (a shared volume in compose)."""

    def __init__(self, root: Path | str) -> None:
        self.root = Path(root).resolve()
        self.uploads = self.root / "uploads"
        self.clouds = self.root / "clouds"
        self.uploads.mkdir(parents=True, exist_ok=True)
        self.clouds.mkdir(parents=True, exist_ok=True)

    def _dir(self, cloud_id: str) -> Path:
        # ids are validated at the edge; this guards the filesystem anyway
        if not cloud_id or "/" in cloud_id or cloud_id.startswith("."):
            raise ValueError(f"bad cloud id {cloud_id!r}")
        return self.clouds / cloud_id

    # -- uploads ------------------------------------------------------------
    def new_upload_path(self) -> Path:
        return self.uploads / f"{uuid.uuid4().hex}.part"

    def adopt_upload(self, cloud_id: str, part: Path, fmt: str) -> Path:
        d = self._dir(cloud_id)
        d.mkdir(parents=True, exist_ok=True)
        _fsync_dir(self.clouds)  # the new directory's entry, before the 202 that names it
        dest = d / f"input.{fmt}"
        os.replace(part, dest)
        _fsync_dir(d)
        return dest

    def input_path(self, cloud_id: str) -> Path:
        d = self._dir(cloud_id)
        found = sorted(d.glob("input.*"))
        if not found:
            raise ArtifactMissing(cloud_id, "input")
        return found[0]

    # -- results ------------------------------------------------------------
    def write_results(self, cloud_id: str, arrays: Mapping[str, np.ndarray]) -> None:
        """Raises ``CloudGone`` (and leaves nothing behind) when the cloud's directory
        was deleted before or while the set was written: never recreates it."""
        d = self._dir(cloud_id)
        if not d.is_dir():
            raise CloudGone(cloud_id)
        for stale in d.glob(".results-*"):  # left by an attempt that died while storing
            shutil.rmtree(stale, ignore_errors=True)
        staging = d / f".results-{uuid.uuid4().hex}"
        try:
            self._write_set(d, staging, arrays)
        except FileNotFoundError:
            if d.is_dir():
                raise
            raise CloudGone(cloud_id) from None  # deleted (renamed away) while we wrote

    def _write_set(self, d: Path, staging: Path, arrays: Mapping[str, np.ndarray]) -> None:
        staging.mkdir()  # not parents=True: a deleted cloud's directory stays deleted
        for name, arr in arrays.items():
            with open(staging / f"{name}.npy", "wb") as f:
                # np.save keeps Fortran order when given an F-contiguous array
                np.save(f, arr, allow_pickle=False)
                f.flush()
                os.fsync(f.fileno())
        _fsync_dir(staging)
        final = d / "results"
        if final.exists():
            # rename() cannot replace a non-empty directory: move the old set
            # aside first; readers see the old set or the new one (or, for the
            # instant between the renames, none, answered as not found)
            old = d / f".results-old-{uuid.uuid4().hex}"
            os.replace(final, old)
            os.replace(staging, final)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(staging, final)
        _fsync_dir(d)

    def add_to_results(self, cloud_id: str, name: str, make: Callable[[], np.ndarray]) -> bool:
        """Add (or replace) one artefact of the cloud's current results set: the array
        ``make()`` returns, made from that set.  True when it is in the cloud's
        current set; False when a re-analysis replaced the set meanwhile.

        The set is pinned (its directory held open) before ``make`` runs, so what
        ``make`` reads is that set or a newer one, and the file goes into the pinned
        set only: a re-analysis replacing the set keeps its own arrays (the added
        file goes with the old set).  The file is written under a temporary name in
        the set, fsynced and renamed over ``<name>.npy``: readers see the old file
        or the new one.  What ``make`` raises propagates, nothing written.

        Raises
        ------
        CloudGone
            The cloud's directory is gone (deleted before or while adding); it is
            never recreated, and nothing is left behind.
        ArtifactMissing
            The cloud has no results set (not analysed yet, or the instant a new
            set replaces the old one).
        """
        d = self._dir(cloud_id)
        try:
            fd = os.open(d / "results", os.O_RDONLY | os.O_DIRECTORY)
        except FileNotFoundError:
            if not d.is_dir():
                raise CloudGone(cloud_id) from None
            raise ArtifactMissing(cloud_id, "results") from None
        try:
            array = make()
            try:
                added = self._add_file(fd, name, array)
            except FileNotFoundError:  # the pinned set was removed while we made it
                if not d.is_dir():
                    raise CloudGone(cloud_id) from None
                return False  # replaced by a re-analysis: its own arrays stand
            if not d.is_dir():  # deleted while we wrote: leave nothing in its trash
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(added, dir_fd=fd)
                raise CloudGone(cloud_id)
            return _same_dir(fd, d / "results")
        finally:
            os.close(fd)

    def _add_file(self, set_fd: int, name: str, array: np.ndarray) -> str:
        """Write ``<name>.npy`` into the set open as ``set_fd`` by fsynced rename;
        returns the file's name.  A set that was removed raises ``FileNotFoundError``
        (a removed directory takes no new files)."""
        final = f"{name}.npy"
        tmp = f".{name}-{uuid.uuid4().hex}.tmp"
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666, dir_fd=set_fd)
        try:
            with os.fdopen(fd, "wb") as f:
                np.save(f, array, allow_pickle=False)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, final, src_dir_fd=set_fd, dst_dir_fd=set_fd)
        except BaseException:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp, dir_fd=set_fd)
            raise
        os.fsync(set_fd)
        return final

    def array_path(self, cloud_id: str, name: str) -> Path:
        p = self._dir(cloud_id) / "results" / f"{name}.npy"
        if not p.is_file():
            raise ArtifactMissing(cloud_id, name)
        return p

    def open_array(self, cloud_id: str, name: str) -> np.ndarray:
        """Read-only memory map of one stored array."""
        try:
            return np.load(
                self._dir(cloud_id) / "results" / f"{name}.npy", mmap_mode="r", allow_pickle=False
            )
        except FileNotFoundError:
            raise ArtifactMissing(cloud_id, name) from None

    def delete(self, cloud_id: str) -> None:
        d = self._dir(cloud_id)
        if d.exists():
            # rename first so a concurrent reader never sees a half-deleted set
            trash = self.clouds / f".deleted-{cloud_id}-{uuid.uuid4().hex}"
            with contextlib.suppress(FileNotFoundError):
                os.replace(d, trash)
                shutil.rmtree(trash, ignore_errors=True)

    def check_writable(self) -> None:
        probe = self.uploads / f".probe-{uuid.uuid4().hex}"
        probe.write_bytes(b"ok")
        probe.unlink()
