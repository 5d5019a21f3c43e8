"""Nothing corrupt trains silently: corrupt shards and data of another generator version each stop
with an error that names the problem."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from fgcltp_jax.data import store
from fgcltp_jax.data.generate import GENERATOR_VERSION
from fgcltp_jax.data.loader import LoaderConfig, TactileLoader

REPO = Path(__file__).resolve().parents[1]


def flip(path: Path, count: int, at: float = 0.5) -> None:
    """Invert ``count`` bytes of ``path`` from the fraction ``at`` of its length on."""
    data = bytearray(path.read_bytes())
    start = int(len(data) * at)
    for i in range(start, start + count):
        data[i] ^= 0xFF
    path.write_bytes(bytes(data))


# ----------------------------------------------------------------------------------------- datasets


@pytest.fixture
def data_copy(pretrain_data, tmp_path):
    root = tmp_path / "data"
    shutil.copytree(pretrain_data, root)
    (root / store.STAMP_NAME).unlink(missing_ok=True)
    return root


def loader(root) -> TactileLoader:
    return TactileLoader(str(root), LoaderConfig(batch_size=8, captions=False, prefetch=0))


def test_the_loader_and_pretrain_refuse_a_shard_with_flipped_bytes(data_copy, tmp_path):
    from experiments import pretrain

    flip(data_copy / "shards" / "shard_00001" / "markers.npy", 64)
    with pytest.raises(store.DatasetError, match=r"shard_00001.markers\.npy: sha256 differs from the manifest"):
        loader(data_copy)
    with pytest.raises(SystemExit, match=r"error: .*shard_00001.markers\.npy: sha256 differs"):
        pretrain.main(["--data", str(data_copy), "--workdir", str(tmp_path / "run"), "--max-steps", "1"])


def test_shards_are_hashed_once_and_again_when_they_change(data_copy, monkeypatch):
    hashed = []
    real = store._sha256_file
    monkeypatch.setattr(store, "_sha256_file", lambda path: hashed.append(path) or real(path))
    monkeypatch.setattr(store, "_VERIFIED", {})
    files = len(json.loads((data_copy / "manifest.json").read_text())["fields"]) * 2
    loader(data_copy)
    assert len(hashed) == files and (data_copy / store.STAMP_NAME).is_file()
    monkeypatch.setattr(store, "_VERIFIED", {})  # a new process: the stamp alone vouches
    loader(data_copy)
    assert len(hashed) == files
    (data_copy / store.STAMP_NAME).unlink()  # this process remembers without the stamp
    loader(data_copy)
    assert len(hashed) == files
    # Flipped bytes with the old mtime put back are still seen (the ctime moved).
    path = data_copy / "shards" / "shard_00000" / "image.npy"
    before = path.stat()
    flip(path, 64)
    os.utime(path, ns=(before.st_atime_ns, before.st_mtime_ns))
    with pytest.raises(store.DatasetError, match=r"shard_00000.image\.npy: sha256 differs"):
        loader(data_copy)


def test_another_generator_version_is_refused_unless_allowed(data_copy, monkeypatch, capsys):
    manifest = data_copy / "manifest.json"
    m = json.loads(manifest.read_text())
    m["metadata"]["generator_version"] = GENERATOR_VERSION - 1
    manifest.write_text(json.dumps(m))
    old = rf"generator_version {GENERATOR_VERSION - 1}, but this code generates version {GENERATOR_VERSION}"
    with pytest.raises(store.DatasetError, match=rf"manifest\.json: written by {old}.*allow_version_mismatch"):
        store.open_dataset(data_copy)
    with pytest.raises(store.DatasetError, match=old):
        loader(data_copy)
    assert store.main(["verify", str(data_copy)]) == 1 and old in capsys.readouterr().err
    with pytest.warns(UserWarning, match=old):
        assert store.main(["verify", str(data_copy), "--allow-version-mismatch"]) == 0
    with pytest.warns(UserWarning, match=old):
        store.open_dataset(data_copy, allow_version_mismatch=True)
    monkeypatch.setenv(store.ALLOW_VERSION_MISMATCH_ENV, "1")
    with pytest.warns(UserWarning, match=old):
        loader(data_copy)
    # The command line of data_tools.verify passes the flag through.
    monkeypatch.delenv(store.ALLOW_VERSION_MISMATCH_ENV)
    run = [sys.executable, "-m", "data_tools.verify", str(data_copy)]
    refused = subprocess.run(run, capture_output=True, text=True, cwd=REPO)
    allowed = subprocess.run([*run, "--allow-version-mismatch"], capture_output=True, text=True, cwd=REPO)
    assert refused.returncode == 1 and "generator_version" in refused.stderr, refused.stderr[-2000:]
    assert allowed.returncode == 0 and allowed.stdout.strip().endswith("ok"), allowed.stderr[-2000:]
