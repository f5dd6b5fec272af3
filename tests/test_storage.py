"""``--out`` as a storage URI (pyarrow.fs): files reach it whole, the driver mirrors it without the
tasks' checkpoints, a task fetches its own checkpoint, and bad URIs or options are one-line errors."""

from __future__ import annotations

import pytest

from safe_rl.cli import main
from safe_rl.execution.storage import Storage, is_uri


def test_push_pull_and_fetch_through_a_file_uri(tmp_path):
    remote = tmp_path / "remote"
    store = Storage(f"file://{remote}", local=tmp_path / "mirror")
    assert store.remote and store.spec() == f"file://{remote}" and is_uri(store.spec())
    records = store.local / "p0" / "records.npz"
    ckpt = store.local / "p0" / "checkpoint.pt"
    records.parent.mkdir(parents=True)
    records.write_bytes(b"records")
    ckpt.write_bytes(b"ckpt")
    store.push(records, ckpt)
    assert (remote / "p0" / "records.npz").read_bytes() == b"records"
    assert (remote / "p0" / "checkpoint.pt").read_bytes() == b"ckpt"
    assert not list(remote.rglob("*.partial"))  # uploaded under a temporary name, then moved
    # a second driver's mirror gets every file but the tasks' checkpoints
    other = Storage(f"file://{remote}", local=tmp_path / "mirror2")
    other.pull()
    assert (other.local / "p0" / "records.npz").read_bytes() == b"records"
    assert not (other.local / "p0" / "checkpoint.pt").exists()
    # a task on another node fetches its own checkpoint into its folder
    task = Storage(f"file://{remote}", local=tmp_path / "node")
    assert task.fetch(task.local / "p0" / "checkpoint.pt")
    assert (task.local / "p0" / "checkpoint.pt").read_bytes() == b"ckpt"
    assert not task.fetch(task.local / "p1" / "checkpoint.pt")
    # push_all: everything the driver wrote, never a checkpoint (only its task writes that)
    ckpt.write_bytes(b"stale")
    (store.local / "summary.csv").write_text("x")
    store.push_all()
    assert (remote / "summary.csv").read_text() == "x" and (remote / "p0" / "checkpoint.pt").read_bytes() == b"ckpt"


def test_a_folder_is_its_own_mirror(tmp_path):
    store = Storage(tmp_path / "out")
    assert not store.remote and store.spec() is None and store.local == tmp_path / "out"
    store.push(tmp_path / "anything")  # nothing to copy
    store.pull()
    assert not (tmp_path / "out").exists()
    with pytest.raises(ValueError, match="local only with a URI"):
        Storage(tmp_path / "out", local=tmp_path / "x")


@pytest.mark.parametrize("out, word", [("", "must name"), ("nosuchscheme://x/y", "not a storage URI")])
def test_bad_storage_is_one_line(out, word):
    with pytest.raises(ValueError, match=word):
        Storage(out)


def test_a_uri_naming_a_file_is_refused(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(ValueError, match="is a file"):
        Storage(f"file://{tmp_path / 'file'}").pull()


@pytest.mark.parametrize("value", ["0", "-3", "nan", "inf", "soon"])
def test_node_wait_must_be_positive_seconds(tmp_path, capsys, value):
    with pytest.raises(SystemExit) as exit_:
        main(["sweep", "configs/sweeps/smoke.yaml", "--out", str(tmp_path / "o"), "--node-wait", value])
    assert exit_.value.code == 2 and "--node-wait" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_a_sweep_into_a_uri_folder_of_something_else_is_refused(tmp_path, capsys):
    (tmp_path / "remote").mkdir()
    (tmp_path / "remote" / "notes.txt").write_text("mine")
    code = main(["sweep", "configs/sweeps/smoke.yaml", "--out", f"file://{tmp_path / 'remote'}", "--no-check"])
    err = capsys.readouterr().err
    assert code == 2 and "not empty" in err and f"file://{tmp_path / 'remote'} " in err  # the URI, not the mirror
    assert sorted(p.name for p in (tmp_path / "remote").iterdir()) == ["notes.txt"]


def test_pull_copies_no_link_no_partial_upload_and_nothing_from_outside(tmp_path):
    remote = tmp_path / "remote"
    (remote / "p0").mkdir(parents=True)
    (remote / "p0" / "records.npz").write_bytes(b"ok")
    (remote / "p0" / ".records.npz.abc.partial").write_bytes(b"half")  # an upload that died
    secret = tmp_path / "secret.txt"
    secret.write_text("not yours")
    (remote / "p0" / "link.txt").symlink_to(secret)  # a link planted in --out
    (remote / "elsewhere").symlink_to(tmp_path, target_is_directory=True)
    store = Storage(f"file://{remote}", local=tmp_path / "mirror")
    store.pull()
    copied = sorted(str(p.relative_to(store.local)) for p in store.local.rglob("*") if p.is_file())
    assert copied == ["p0/records.npz"]
    assert not store.fetch(store.local / "p0" / "link.txt")  # a task does not follow a link either


def test_a_uri_fsspec_opens_works_beside_pyarrows_and_the_mirror_is_removed(tmp_path):
    with Storage("memory://safe_rl_test/out") as store:  # fsspec's in-memory filesystem, through pyarrow
        assert store.remote
        path = store.local / "a.txt"
        path.write_text("x")
        store.push(path)
        mirror = store.local
        other = Storage("memory://safe_rl_test/out", local=tmp_path / "m2")
        other.pull()
        assert (other.local / "a.txt").read_text() == "x"
    assert not mirror.exists()  # the temporary mirror goes with the block; the URI keeps the file


def test_an_unwritable_uri_is_a_storage_error_naming_it(tmp_path):
    from safe_rl.execution.storage import StorageError

    (tmp_path / "remote").mkdir()
    (tmp_path / "remote" / "a").write_text("a file where the folder should go")
    store = Storage(f"file://{tmp_path / 'remote'}", local=tmp_path / "mirror")
    path = store.local / "a" / "b.txt"
    path.parent.mkdir(parents=True)
    path.write_text("x")
    with pytest.raises(StorageError, match=f"file://{tmp_path / 'remote'}: cannot write"):
        store.push(path)
    assert (tmp_path / "remote" / "a").read_text() == "a file where the folder should go"  # nothing overwritten
