"""The directory artifact store: whole-set atomic writes, one artefact added to a
set atomically, read-only memory maps."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from jobs.artifacts import Artifact
from jobs.errors import ArtifactMissing, CloudGone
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


def _leftovers(store: DirectoryStore) -> list[str]:
    """Temporary files and directories anywhere under clouds/."""
    return sorted(p.name for p in store.clouds.rglob(".*"))


def test_an_artefact_is_added_to_the_set_by_rename(store: DirectoryStore) -> None:
    _uploaded(store, "cld_e")
    store.write_results("cld_e", {"x": np.arange(3.0), "y": np.zeros(2)})
    before = store.open_array("cld_e", "y")  # a reader's map of the old file
    assert store.add_to_results("cld_e", "z", lambda: np.arange(5))
    assert store.add_to_results("cld_e", "y", lambda: np.ones(4))
    assert np.array_equal(store.open_array("cld_e", "z"), np.arange(5))
    assert np.array_equal(store.open_array("cld_e", "y"), np.ones(4))
    assert np.array_equal(store.open_array("cld_e", "x"), np.arange(3.0))  # the rest kept
    # replaced by rename, not rewritten in place: the open map still reads the old array
    assert np.array_equal(before, np.zeros(2))
    assert _leftovers(store) == []


def test_a_failed_add_leaves_the_old_file_and_no_temporary(store: DirectoryStore) -> None:
    _uploaded(store, "cld_f")
    store.write_results("cld_f", {"y": np.zeros(2)})
    with pytest.raises(ValueError):  # an object array cannot be saved without pickle
        store.add_to_results("cld_f", "y", lambda: np.array([{}, None], dtype=object))

    def fail() -> np.ndarray:
        raise RuntimeError("made nothing")

    with pytest.raises(RuntimeError):
        store.add_to_results("cld_f", "w", fail)
    assert np.array_equal(store.open_array("cld_f", "y"), np.zeros(2))
    assert sorted(p.name for p in (store.clouds / "cld_f" / "results").iterdir()) == ["y.npy"]
    assert _leftovers(store) == []


def test_adding_never_recreates_a_deleted_cloud(store: DirectoryStore) -> None:
    with pytest.raises(CloudGone):
        store.add_to_results("cld_g", "z", lambda: np.zeros(1))  # never existed
    _uploaded(store, "cld_g")
    with pytest.raises(ArtifactMissing):
        store.add_to_results("cld_g", "z", lambda: np.zeros(1))  # not analysed yet
    store.write_results("cld_g", {"x": np.zeros(1)})

    def deleted_meanwhile() -> np.ndarray:
        store.delete("cld_g")
        return np.zeros(1)

    with pytest.raises(CloudGone):
        store.add_to_results("cld_g", "z", deleted_meanwhile)
    assert not list(store.clouds.iterdir())  # neither the cloud nor its trash
    with pytest.raises(CloudGone):
        store.add_to_results("cld_g", "z", lambda: np.zeros(1))
    assert not list(store.clouds.iterdir())


def test_an_add_to_a_replaced_set_goes_with_the_old_set(store: DirectoryStore) -> None:
    _uploaded(store, "cld_h")
    store.write_results("cld_h", {"x": np.zeros(1)})

    def reanalysed() -> np.ndarray:
        store.write_results("cld_h", {"x": np.ones(1), "z": np.full(2, 7.0)})
        return np.zeros(3)  # made from the old set

    assert not store.add_to_results("cld_h", "z", reanalysed)
    assert np.array_equal(store.open_array("cld_h", "z"), np.full(2, 7.0))  # the new set's own
    assert np.array_equal(store.open_array("cld_h", "x"), np.ones(1))
    assert _leftovers(store) == []

    # the old set moved aside but not yet removed (the instant between the renames)
    d = store.clouds / "cld_h"

    def moved_aside() -> np.ndarray:
        os.replace(d / "results", d / ".results-old-test")
        (d / "results").mkdir()
        return np.zeros(3)

    assert not store.add_to_results("cld_h", "w", moved_aside)
    assert not (d / "results" / "w.npy").exists()
    assert (d / ".results-old-test" / "w.npy").is_file()  # it went with the old set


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
