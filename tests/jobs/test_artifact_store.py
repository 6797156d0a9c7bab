"""The directory artifact store: whole-set atomic writes, read-only memory maps."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from jobs.artifacts import Artifact
from jobs.errors import ArtifactMissing
from jobs.store import DirectoryStore


@pytest.fixture()
def store(tmp_path: Path) -> DirectoryStore:
    return DirectoryStore(tmp_path)


def _uploaded(store: DirectoryStore, cloud_id: str) -> None:
    """Results belong to an adopted upload: the store never makes a cloud's directory
    for them (a cloud deleted while its job stored results must stay deleted)."""
    part = store.new_upload_path()
    part.write_bytes(b"ply\n")
    store.adopt_upload(cloud_id, part, "ply")


def test_results_are_written_as_one_set_and_replaced_whole(store: DirectoryStore) -> None:
    _uploaded(store, "cld_a")
    store.write_results("cld_a", {"x": np.arange(3.0), "y": np.ones(2)})
    store.write_results("cld_a", {"x": np.arange(4.0)})
    assert np.array_equal(store.open_array("cld_a", "x"), np.arange(4.0))
    with pytest.raises(ArtifactMissing):
        store.open_array("cld_a", "y")  # the old set is gone entirely
    assert not list((store.clouds / "cld_a").glob(".results-*"))


def test_a_stale_staging_directory_is_cleaned(store: DirectoryStore) -> None:
    stale = store.clouds / "cld_b" / ".results-dead"
    stale.mkdir(parents=True)
    (stale / "x.npy").write_bytes(b"partial")
    store.write_results("cld_b", {"x": np.zeros(1)})
    assert not stale.exists()


def test_reads_are_read_only_memory_maps_and_signature_columns_contiguous(
    store: DirectoryStore,
) -> None:
    sig = np.asfortranarray(np.random.default_rng(0).random((50, 7)))
    _uploaded(store, "cld_c")
    store.write_results("cld_c", {Artifact.SIGNATURE: sig})
    m = store.open_array("cld_c", Artifact.SIGNATURE)
    assert isinstance(m, np.memmap) and not m.flags.writeable
    assert m.flags.f_contiguous and m[:, 3].flags.contiguous
    assert np.array_equal(m, sig)


def test_uploads_are_adopted_by_rename_and_deleted_with_the_cloud(store: DirectoryStore) -> None:
    part = store.new_upload_path()
    part.write_bytes(b"ply\n")
    dest = store.adopt_upload("cld_d", part, "ply")
    assert not part.exists() and store.input_path("cld_d") == dest
    store.write_results("cld_d", {"x": np.zeros(1)})
    store.delete("cld_d")
    assert not (store.clouds / "cld_d").exists()
    assert not list(store.clouds.iterdir())
    store.delete("cld_d")  # idempotent


@pytest.mark.parametrize("bad", ["", "../x", ".hidden", "a/b"])
def test_ids_cannot_escape_the_store(store: DirectoryStore, bad: str) -> None:
    with pytest.raises(ValueError):
        store.input_path(bad)


def test_check_writable(store: DirectoryStore) -> None:
    store.check_writable()
    assert not list(store.uploads.iterdir())
