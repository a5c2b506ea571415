"""Tests of terdagger.data: round trips, validation, schema checks, and crash safety for real
(KeyboardInterrupt, deferred SIGINT, SIGKILL of a writer process at chosen stages and at random times)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import zarr

import terdagger
from terdagger.data import (
    SCHEMA_VERSION,
    STEP_KEYS,
    EpisodeStore,
    InvalidEpisodeError,
    StoreError,
    pose_key,
)
from terdagger.data import store as store_mod
from terdagger.data.synthetic import synthetic_episode

HW = (24, 32)
META = {"task": "two_pin_plug", "fps": 50, "seed": 7, "controller": {"K_pos": 2000.0, "K_rot": 150.0}}
EXTRAS = {"base_action": pose_key("base policy action"), "pred_wrench": (6,)}
SRC = str(Path(terdagger.__file__).resolve().parents[1])


def make_episode(T: int, seed: int, hw: tuple[int, int] = HW, extras: bool = False) -> dict[str, np.ndarray]:
    return synthetic_episode(T, hw, seed, extra_keys=EXTRAS if extras else None)


def assert_episode_equal(got: dict[str, np.ndarray], want: dict[str, np.ndarray], store: EpisodeStore) -> None:
    assert set(got) == set(want)
    for k, v in want.items():
        spec = store.specs[k]
        assert got[k].dtype == np.dtype(spec.dtype), k
        np.testing.assert_array_equal(got[k], np.asarray(v).astype(spec.dtype), err_msg=k)


@pytest.fixture
def store(tmp_path: Path):
    s = EpisodeStore.create(tmp_path / "demo.zarr", meta=META, image_hw=HW)
    yield s
    s.close()


# ---------------------------------------------------------------------------- round trips
def test_round_trip_and_flat_layout(store: EpisodeStore, tmp_path: Path) -> None:
    lengths = [5, 9, 3]
    eps = [make_episode(T, seed=i) for i, T in enumerate(lengths)]
    for i, ep in enumerate(eps):
        assert store.add_episode(ep, {"seed": i, "success": bool(i % 2)}) == i
    assert len(store) == 3 and store.num_steps == sum(lengths)
    np.testing.assert_array_equal(store.episode_lengths(), lengths)
    np.testing.assert_array_equal(store.episode_ends(), np.cumsum(lengths))
    assert store.episode_slice(1) == slice(5, 14)
    assert store.episode_meta(2) == {"seed": 2, "success": False}
    store.close()

    r = EpisodeStore.open(tmp_path / "demo.zarr", "r")
    for i, ep in enumerate(eps):
        assert_episode_equal(r.get_episode(i), ep, r)
    flat = r.array("ee_pose")
    assert flat.shape == (17, 7) and flat.dtype == np.float64
    np.testing.assert_array_equal(flat[:], np.concatenate([ep["ee_pose"] for ep in eps]))  # float64 exact
    np.testing.assert_array_equal(r.array("front")[r.episode_slice(2)], eps[2]["front"])
    assert set(r.get_episode(-1, keys=["phase", "source"])) == {"phase", "source"}
    meta = r.meta
    assert meta["task"] == "two_pin_plug" and meta["controller"] == META["controller"]
    assert meta["image_hw"] == HW and meta["terdagger_version"] == terdagger.__version__
    assert meta["schema_version"] == SCHEMA_VERSION
    assert list(r.keys) == list(STEP_KEYS)
    with pytest.raises(IndexError, match="3 episodes"):
        r.get_episode(3)
    with pytest.raises(KeyError, match="unknown keys"):
        r.get_episode(0, keys=["wrenches"])
    r.close()


def test_on_disk_dtypes_and_chunks(store: EpisodeStore) -> None:
    store.add_episode(make_episode(6, seed=0))
    z = zarr.open_group(store.path, mode="r")
    assert z["data/ee_pose"].dtype == np.float64 and z["data/action"].dtype == np.float64
    assert z["data/ee_wrench"].dtype == np.float32 and z["data/joint_torque"].dtype == np.float32
    assert z["data/front"].dtype == np.uint8 and z["data/intervention"].dtype == np.bool_
    assert z["data/front"].chunks == (store_mod.IMAGE_CHUNK_STEPS, *HW, 3)
    assert json.loads((store.path / "episodes.json").read_text())["episode_ends"] == [6]


def test_inputs_not_mutated(store: EpisodeStore) -> None:
    ep = make_episode(7, seed=3)
    ep["ee_wrench"] = ep["ee_wrench"].astype(np.float64)
    before = {k: v.copy() for k, v in ep.items()}
    store.add_episode(ep)
    for k in ep:
        np.testing.assert_array_equal(ep[k], before[k], err_msg=k)
        assert ep[k].dtype == before[k].dtype


def test_step_array_indexing(store: EpisodeStore) -> None:
    eps = [make_episode(T, seed=i) for i, T in enumerate([6, 4])]
    for ep in eps:
        store.add_episode(ep)
    ref = np.concatenate([ep["ee_wrench"] for ep in eps]).astype(np.float32)
    a = store.array("ee_wrench")
    assert len(a) == 10 and a.shape == (10, 6)
    np.testing.assert_array_equal(a[3], ref[3])
    np.testing.assert_array_equal(a[-1], ref[-1])
    np.testing.assert_array_equal(a[1:9:3], ref[1:9:3])
    np.testing.assert_array_equal(a[8:2:-2], ref[8:2:-2])
    np.testing.assert_array_equal(a[[7, 2, 2, -1]], ref[[7, 2, 2, -1]])
    mask = np.arange(10) % 3 == 0
    np.testing.assert_array_equal(a[mask], ref[mask])
    np.testing.assert_array_equal(a[4, 2], ref[4, 2])
    np.testing.assert_array_equal(a[[1, 0], 2], ref[[1, 0], 2])
    np.testing.assert_array_equal(np.asarray(a), ref)
    assert a[[]].shape == (0, 6)
    for bad in (10, -11, [0, 10]):
        with pytest.raises(IndexError, match="out of range"):
            a[bad]


# ---------------------------------------------------------------------------- validation
def _bad(name: str):
    def edit(ep):
        T = len(ep["ee_pose"])
        if name == "missing":
            del ep["wrist"]
        elif name == "unknown":
            ep["gripper"] = np.zeros((T, 1))
        elif name == "length":
            ep["ee_wrench"] = ep["ee_wrench"][:-1]
        elif name == "nan":
            ep["ee_wrench"][3, 2] = np.nan
        elif name == "inf":
            ep["action"][1, 0] = np.inf
        elif name == "shape":
            ep["front"] = ep["front"][:, :, :-1]
        elif name == "float_image":
            ep["wrist"] = ep["wrist"].astype(np.float32)
        elif name == "quat":
            ep["ee_pose"][2, 3:] *= 1.1
        elif name == "flag":
            ep["intervention"] = np.full(T, 2)
        elif name == "tag":
            ep["phase"] = np.full(T, 200)
        elif name == "overflow":
            ep["joint_vel"][0, 0] = 1e300
        elif name == "empty":
            for k in ep:
                ep[k] = ep[k][:0]
        return ep

    return edit


@pytest.mark.parametrize(
    ("case", "pattern"),
    [
        ("missing", r"episode 2: missing keys \['wrist'\]"),
        ("unknown", r"episode 2: .*unknown keys \['gripper'\]"),
        ("length", r"episode 2: mismatched lengths, key 'ee_wrench' has 7 steps"),
        ("nan", r"episode 2, key 'ee_wrench': NaN or inf at step 3"),
        ("inf", r"episode 2, key 'action': NaN or inf at step 1"),
        ("shape", r"episode 2, key 'front': expected shape \(T, 24, 32, 3\)"),
        ("float_image", r"episode 2, key 'wrist': images must be uint8"),
        ("quat", r"episode 2, key 'ee_pose': quaternion .* step 2"),
        ("flag", r"episode 2, key 'intervention': flags must be bool"),
        ("tag", r"episode 2, key 'phase': tags must lie in \[-128, 127\]"),
        ("overflow", r"episode 2, key 'joint_vel': value at step 0 overflows float32"),
        ("empty", r"episode 2, key 'front': an episode needs at least one step"),
    ],
)
def test_bad_episode_refused_with_episode_and_key(store: EpisodeStore, case: str, pattern: str) -> None:
    store.add_episode(make_episode(4, seed=0))
    store.add_episode(make_episode(5, seed=1))
    with pytest.raises(InvalidEpisodeError, match=pattern):
        store.add_episode(_bad(case)(make_episode(8, seed=2)))
    assert len(store) == 2 and store.num_steps == 9  # nothing written
    assert store.add_episode(make_episode(3, seed=9)) == 2


def test_episode_meta_must_be_json(store: EpisodeStore) -> None:
    with pytest.raises(InvalidEpisodeError, match=r"episode 0 meta\['f'\]: builtin_function_or_method"):
        store.add_episode(make_episode(3, seed=0), {"f": print})
    store.add_episode(make_episode(3, seed=0), {"seed": np.int64(4), "offset": np.array([1.0, 2.0])})
    assert store.episode_meta(0) == {"seed": 4, "offset": [1.0, 2.0]}


def test_read_only_and_closed(store: EpisodeStore, tmp_path: Path) -> None:
    store.add_episode(make_episode(3, seed=0))
    r = EpisodeStore.open(store.path, "r")  # readers do not need the writer lock
    with pytest.raises(StoreError, match="read-only"):
        r.add_episode(make_episode(3, seed=1))
    r.close()
    with pytest.raises(StoreError, match="closed"):
        r.get_episode(0)
    with pytest.raises(ValueError, match="mode must be 'r' or 'a'"):
        EpisodeStore.open(store.path, "w")  # type: ignore[arg-type]


def test_single_writer_lock(store: EpisodeStore) -> None:
    with pytest.raises(StoreError, match="open for appending by another process"):
        EpisodeStore.open(store.path, "a")
    store.close()
    EpisodeStore.open(store.path, "a").close()


def test_refresh_sees_new_episodes(store: EpisodeStore) -> None:
    store.add_episode(make_episode(3, seed=0))
    r = EpisodeStore.open(store.path, "r")
    store.add_episode(make_episode(4, seed=1))
    assert len(r) == 1
    r.refresh()
    assert len(r) == 2 and len(r.array("front")) == 7
    assert_episode_equal(r.get_episode(1), make_episode(4, seed=1), r)


# ---------------------------------------------------------------------------- create / open errors
def test_create_refuses_existing_and_bad_meta(tmp_path: Path) -> None:
    path = tmp_path / "s.zarr"
    with pytest.raises(StoreError, match=r"missing \['fps'\]; required: \['task', 'fps'\]"):
        EpisodeStore.create(path, meta={"task": "usb"}, image_hw=HW)
    with pytest.raises(StoreError, match="filled in by the store"):
        EpisodeStore.create(path, meta={**META, "image_hw": [1, 2]}, image_hw=HW)
    with pytest.raises(StoreError, match="fps"):
        EpisodeStore.create(path, meta={"task": "usb", "fps": 0}, image_hw=HW)
    with pytest.raises(StoreError, match="image_hw"):
        EpisodeStore.create(path, meta=META, image_hw=(0, 32))
    assert not path.exists()
    with EpisodeStore.create(path, meta=META, image_hw=HW) as s:
        s.add_episode(make_episode(3, seed=0))
    with pytest.raises(StoreError, match="already exists"):
        EpisodeStore.create(path, meta=META, image_hw=HW)
    with EpisodeStore.create(path, meta=META, image_hw=HW, exist_ok=True) as s:
        assert len(s) == 1 and s.mode == "a"
    with pytest.raises(StoreError, match="different meta: task: stored 'two_pin_plug' vs given 'usb'"):
        EpisodeStore.create(path, meta={**META, "task": "usb"}, image_hw=HW, exist_ok=True)
    with pytest.raises(StoreError, match="image size or extras differ"):
        EpisodeStore.create(path, meta=META, image_hw=(48, 64), exist_ok=True)
    EpisodeStore.open(path, "a").close()  # the failed exist_ok attempts released the lock
    assert [p.name for p in tmp_path.iterdir()] == ["s.zarr"]  # no temporary directories left


def test_open_refuses_non_stores(tmp_path: Path) -> None:
    with pytest.raises(StoreError, match="no episode store"):
        EpisodeStore.open(tmp_path / "nope.zarr")
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "notes.partial").write_text("not ours")
    with pytest.raises(StoreError, match="no zarr.json"):
        EpisodeStore.open(tmp_path / "empty", "a")
    assert [p.name for p in (tmp_path / "empty").iterdir()] == ["notes.partial"]  # untouched, no lock file
    zarr.open_group(tmp_path / "plain.zarr", mode="w").attrs["x"] = 1
    (tmp_path / "plain.zarr" / "x.partial").write_text("not ours")
    with pytest.raises(StoreError, match="not a terdagger episode store"):
        EpisodeStore.open(tmp_path / "plain.zarr", "a")
    assert (tmp_path / "plain.zarr" / "x.partial").exists()


def _edit_root_attrs(path: Path, edit) -> None:
    meta_file = path / "zarr.json"
    doc = json.loads(meta_file.read_text())
    edit(doc["attributes"]["terdagger"])
    meta_file.write_text(json.dumps(doc))


def test_open_refuses_other_schema(store: EpisodeStore) -> None:
    store.add_episode(make_episode(3, seed=0))
    store.close()
    newer = SCHEMA_VERSION + 1
    _edit_root_attrs(store.path, lambda a: a.update(schema_version=newer, terdagger_version="9.9"))
    expected = rf"schema version {newer} \(terdagger 9.9\).*reads schema versions 1, 2 only"
    with pytest.raises(StoreError, match=expected):
        EpisodeStore.open(store.path, "a")


def test_open_refuses_changed_key_spec(store: EpisodeStore) -> None:
    store.close()
    _edit_root_attrs(store.path, lambda a: a["keys"]["ee_wrench"].update(shape=[3]))
    with pytest.raises(StoreError, match=r"keys \['ee_wrench'\] differ from schema version"):
        EpisodeStore.open(store.path)


def test_open_refuses_missing_key_array(store: EpisodeStore) -> None:
    for i in range(2):
        store.add_episode(make_episode(3, seed=i))
    store.close()
    shutil.rmtree(store.path / "data" / "wrist")
    with pytest.raises(StoreError, match=r"missing array data/wrist \(episodes 0-1 lack key 'wrist'\)"):
        EpisodeStore.open(store.path)


def test_open_refuses_short_array_naming_episode(store: EpisodeStore) -> None:
    for i, T in enumerate([4, 4, 4]):
        store.add_episode(make_episode(T, seed=i))
    store.close()
    zarr.open_array(store.path / "data" / "ee_wrench", mode="r+").resize((10, 6))
    with pytest.raises(StoreError, match=r"'ee_wrench' holds 10 steps .* need 12: episode 2 \(steps 8-12\)"):
        EpisodeStore.open(store.path)


def test_open_refuses_nan_on_disk_naming_episode(store: EpisodeStore) -> None:
    for i in range(3):
        store.add_episode(make_episode(4, seed=i))
    store.close()
    zarr.open_array(store.path / "data" / "joint_torque", mode="r+")[9, 1] = np.nan  # episode 2, step 1
    with pytest.raises(InvalidEpisodeError, match=r"episode 2, key 'joint_torque': NaN or inf at step 1"):
        EpisodeStore.open(store.path)
    s = EpisodeStore.open(store.path, verify=False)  # opt out, e.g. to salvage the other episodes
    assert_episode_equal(s.get_episode(1), make_episode(4, seed=1), s)


def test_open_refuses_malformed_commit_record(store: EpisodeStore) -> None:
    store.close()
    (store.path / "episodes.json").write_text('{"episode_ends": [3, 2]')
    with pytest.raises(StoreError, match="malformed commit record"):
        EpisodeStore.open(store.path)
    (store.path / "episodes.json").write_text(
        json.dumps({"schema_version": SCHEMA_VERSION, "episode_ends": [3, 2], "episode_meta": [{}, {}]})
    )
    with pytest.raises(StoreError, match="episode_ends must increase; episode 1"):
        EpisodeStore.open(store.path)


# ---------------------------------------------------------------------------- extra keys
def test_extra_keys(tmp_path: Path) -> None:
    path = tmp_path / "residual.zarr"
    with EpisodeStore.create(path, meta=META, image_hw=HW, extra_keys=EXTRAS) as s:
        assert s.keys[-2:] == ("base_action", "pred_wrench")
        missing = r"episode 0: missing keys \['base_action', 'pred_wrench'\]"
        with pytest.raises(InvalidEpisodeError, match=missing):
            s.add_episode(make_episode(4, seed=0))
        s.add_episode(make_episode(4, seed=0, extras=True))
    with EpisodeStore.open(path) as r:
        assert r.specs["base_action"].dtype == "float64" and r.specs["pred_wrench"].dtype == "float32"
        assert_episode_equal(r.get_episode(0), make_episode(4, seed=0, extras=True), r)
    with pytest.raises(StoreError, match="clashes with a required key"):
        EpisodeStore.create(tmp_path / "x.zarr", meta=META, image_hw=HW, extra_keys={"action": (7,)})
    with pytest.raises(StoreError, match="image size or extras differ"):
        EpisodeStore.create(path, meta=META, image_hw=HW, exist_ok=True)  # without the extras


# ---------------------------------------------------------------------------- compression / size
def test_images_compress_and_size_report(tmp_path: Path) -> None:
    hw, T = (120, 160), 40
    with EpisodeStore.create(tmp_path / "big.zarr", meta=META, image_hw=hw) as s:
        s.add_episode(make_episode(T, seed=0, hw=hw))
        s.add_episode(make_episode(T, seed=1, hw=hw))
        raw_front = 2 * T * hw[0] * hw[1] * 3
        by_key = s.nbytes_by_key()
        assert by_key["front"] < raw_front / 10, by_key  # rendered-like frames compress well
        total = s.nbytes_on_disk()
        assert total >= sum(by_key.values())
        assert s.bytes_per_episode() == pytest.approx(total / 2)
    with EpisodeStore.create(tmp_path / "empty.zarr", meta=META, image_hw=hw) as e:
        with pytest.raises(StoreError, match="no episodes"):
            e.bytes_per_episode()


# ---------------------------------------------------------------------------- crash safety, in process
INTERRUPT_STAGES = ["write:front", "write:ee_wrench", "write:source", "before_commit", "commit_replace"]


@pytest.mark.parametrize("stage", INTERRUPT_STAGES + ["after_commit"])
def test_keyboard_interrupt_mid_append(store: EpisodeStore, monkeypatch: pytest.MonkeyPatch, stage: str) -> None:
    eps = [make_episode(T, seed=i) for i, T in enumerate([5, 6, 7])]
    store.add_episode(eps[0])
    store.add_episode(eps[1])

    def hook(name: str) -> None:
        if name == stage:
            raise KeyboardInterrupt

    monkeypatch.setattr(store_mod, "_test_hook", hook)
    with pytest.raises(KeyboardInterrupt):
        store.add_episode(eps[2])
    monkeypatch.setattr(store_mod, "_test_hook", None)
    committed = 3 if stage == "after_commit" else 2
    assert len(store) == committed
    with EpisodeStore.open(store.path, "r") as r:  # a fresh reader sees the same complete episodes
        assert len(r) == committed and r.num_steps == sum(len(e["ee_pose"]) for e in eps[:committed])
        for i in range(committed):
            assert_episode_equal(r.get_episode(i), eps[i], r)
    # the same writer keeps appending; the next episode lands right after the committed ones
    extra = make_episode(4, seed=42)
    assert store.add_episode(extra) == committed
    store.close()
    with EpisodeStore.open(store.path, "a") as s:
        assert_episode_equal(s.get_episode(committed), extra, s)
        assert all(s.array(k).zarr.shape[0] == s.num_steps for k in s.keys)
        assert not [p for p in s.path.rglob("*") if "partial" in p.name]


def test_ctrl_c_is_deferred_until_commit(store: EpisodeStore, monkeypatch: pytest.MonkeyPatch) -> None:
    ep = make_episode(6, seed=5)
    seen: list[str] = []

    def hook(name: str) -> None:
        seen.append(name)
        if name == "write:ee_pose":
            os.kill(os.getpid(), signal.SIGINT)  # a real Ctrl-C in the middle of the write

    monkeypatch.setattr(store_mod, "_test_hook", hook)
    with pytest.raises(KeyboardInterrupt):
        store.add_episode(ep)
    assert "before_commit" in seen and "after_commit" not in seen  # delivered right after the commit
    assert len(store) == 1
    assert_episode_equal(store.get_episode(0), ep, store)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


# ---------------------------------------------------------------------------- crash safety, SIGKILL
WRITER = textwrap.dedent(
    """
    import sys, time
    sys.path[:0] = [{src!r}, {tests!r}]
    from test_data_store import make_episode, META, HW
    from terdagger.data import EpisodeStore
    from terdagger.data import store as store_mod

    path, stage, n_total = sys.argv[1], sys.argv[2], int(sys.argv[3])
    store = EpisodeStore.create(path, meta=META, image_hw=HW, exist_ok=True)
    target = len(store) + 1  # block inside the second episode this process appends

    def hook(name):
        if name == "after_commit":
            print("committed", len(store), flush=True)
        if name == stage and len(store) == target:
            print("at", name, flush=True)
            time.sleep(600)

    store_mod._test_hook = hook
    while len(store) < n_total:
        i = len(store)
        store.add_episode(make_episode(3 + (7 * i) % 11, seed=i), {{"seed": i}})
    print("done", flush=True)
    """
)


def _spawn_writer(tmp_path: Path, path: Path, stage: str, n_total: int) -> subprocess.Popen:
    script = tmp_path / "writer.py"
    script.write_text(WRITER.format(src=SRC, tests=str(Path(__file__).parent)))
    return subprocess.Popen(
        [sys.executable, str(script), str(path), stage, str(n_total)],
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": SRC},
    )


def _check_store_after_kill(path: Path, min_episodes: int) -> int:
    with EpisodeStore.open(path, "r") as r:  # opens, shows only complete episodes, intact
        assert len(r) >= min_episodes
        for i in range(len(r)):
            T = 3 + (7 * i) % 11
            assert r.episode_meta(i) == {"seed": i}
            assert_episode_equal(r.get_episode(i), make_episode(T, seed=i), r)
        assert all(len(r.array(k)) == r.num_steps for k in r.keys)
        return len(r)


@pytest.mark.parametrize("stage", ["write:wrist", "before_commit", "commit_replace"])
def test_sigkill_at_stage(tmp_path: Path, stage: str) -> None:
    path = tmp_path / "killed.zarr"
    proc = _spawn_writer(tmp_path, path, stage, n_total=100)
    try:
        lines = []
        for line in proc.stdout:  # type: ignore[union-attr]
            lines.append(line.strip())
            if line.startswith("at "):
                break
        assert lines[-1] == f"at {stage}", lines
    finally:
        proc.kill()
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    leftovers = [p for p in path.rglob("*") if "partial" in p.name]
    if stage == "commit_replace":
        assert leftovers  # the new commit record was written but never put in place
    assert _check_store_after_kill(path, 1) == 1
    with EpisodeStore.open(path, "a") as s:  # repairs: truncates the tail, removes temporaries
        assert not [p for p in path.rglob("*") if "partial" in p.name]
        assert all(s.array(k).zarr.shape[0] == s.num_steps for k in s.keys)
        ep = make_episode(3 + 7 % 11, seed=1)
        assert s.add_episode(ep, {"seed": 1}) == 1
    assert _check_store_after_kill(path, 2) == 2


def test_sigkill_at_random_times(tmp_path: Path) -> None:
    """A writer appends non-stop and is SIGKILLed at random moments, three times in a row."""
    path = tmp_path / "random.zarr"
    rng = np.random.default_rng(0)
    n = 0
    for _ in range(3):
        proc = _spawn_writer(tmp_path, path, "never", n_total=10_000)
        try:
            last = -1
            for line in proc.stdout:  # type: ignore[union-attr]
                if line.startswith("committed"):
                    last = int(line.split()[1])
                    break
            time.sleep(rng.uniform(0.0, 0.3))
        finally:
            proc.kill()
            proc.wait(timeout=30)
        assert proc.returncode == -signal.SIGKILL
        n_new = _check_store_after_kill(path, max(last, n))
        assert n_new >= n
        n = n_new
    assert n >= 3


# ---------------------------------------------------------------------------- derived stores (frames of a source)
IMAGES = ("front", "wrist")


def _source(path: Path, codec: str, lengths=(6, 9, 5)) -> list[dict[str, np.ndarray]]:
    eps = [synthetic_episode(T, HW, seed=i, extra_keys=EXTRAS, image_noise=3) for i, T in enumerate(lengths)]
    with EpisodeStore.create(path, meta=META, image_hw=HW, extra_keys=EXTRAS, image_codec=codec) as s:
        for i, ep in enumerate(eps):
            s.add_episode(ep, {"seed": i})
    return eps


def _lowdim(ep: dict[str, np.ndarray], rows: np.ndarray | slice) -> dict[str, np.ndarray]:
    return {k: v[rows] for k, v in ep.items() if k not in IMAGES}


@pytest.mark.parametrize("codec", ["lossless", "jpeg"])
def test_a_derived_store_serves_exactly_the_source_frames(tmp_path: Path, codec: str) -> None:
    from terdagger.training.datasets import ChunkDataset

    _source(tmp_path / "src.zarr", codec)
    src = EpisodeStore.open(tmp_path / "src.zarr")
    decoded = [src.get_episode(i) for i in range(len(src))]  # the source's own frames, episode by episode
    flat = {cam: np.concatenate([d[cam] for d in decoded]) for cam in IMAGES}
    rows = [np.array([19, 0, 0, 7, 14]), np.arange(6, 15)[::-1], np.array([3])]  # across episodes, repeated
    steps = [synthetic_episode(len(r), HW, seed=10 + i, extra_keys=EXTRAS) for i, r in enumerate(rows)]
    path = tmp_path / "sub" / "derived.zarr"
    with EpisodeStore.create(path, meta={**META, "kind": "x"}, image_hw=HW, extra_keys=EXTRAS, frames_from=src) as d:
        for i, (r, ep) in enumerate(zip(rows, steps)):
            assert d.add_episode(_lowdim(ep, slice(None)), {"i": i}, frame_rows=r) == i
    assert root_attrs(path)["frames_from"]["path"] == "../../src.zarr"
    with EpisodeStore.open(path) as d:
        assert d.image_codec == src.image_codec and d.frames_source is not None
        for i, (r, ep) in enumerate(zip(rows, steps)):
            got = d.get_episode(i)
            for cam in IMAGES:
                np.testing.assert_array_equal(got[cam], flat[cam][r])  # bit for bit the frames the source serves
                np.testing.assert_array_equal(d.array(cam)[d.episode_slice(i)], src.array(cam)[r])
            for k in got:
                if k not in IMAGES:
                    np.testing.assert_array_equal(got[k], np.asarray(ep[k]).astype(d.specs[k].dtype))
        all_rows = np.concatenate(rows)
        np.testing.assert_array_equal(d.array("front").source_rows, all_rows)
        for j in (0, 4, 13, -1):
            np.testing.assert_array_equal(d.array("wrist")[j], flat["wrist"][all_rows[j]])
        d.verify(images=True)
        # the training loader reads them through the same view
        ds = ChunkDataset([d], [(0, 1)], IMAGES, HW, chunk_size=4)
        np.testing.assert_array_equal(ds._read_images(0, 2).numpy(), np.stack([flat[c][rows[1][2]] for c in IMAGES]))
        # small: no image bytes, one int64 row per step
        by_key = d.nbytes_by_key()
        assert by_key["front"] == by_key["wrist"] == 0 and 0 < by_key["frame_row"] < 4096
        assert not (path / "data" / "front").exists()
        src_by_key = src.nbytes_by_key()
        assert d.nbytes_on_disk() < src.nbytes_on_disk() - src_by_key["front"] - src_by_key["wrist"] + 4096
    src.close()


def test_a_derived_store_refuses_a_missing_or_changed_source(tmp_path: Path) -> None:
    _source(tmp_path / "src.zarr", "jpeg")
    path = tmp_path / "d.zarr"
    with EpisodeStore.create(path, meta=META, image_hw=HW, extra_keys=EXTRAS, frames_from=tmp_path / "src.zarr") as d:
        d.add_episode(_lowdim(synthetic_episode(3, HW, 1, EXTRAS), slice(None)), frame_rows=[0, 6, 7])  # episodes 0-1
    more = synthetic_episode(4, HW, seed=8, extra_keys=EXTRAS)
    with EpisodeStore.open(tmp_path / "src.zarr", "a") as s:  # appending to the source changes nothing it indexes
        s.add_episode(more)
    with EpisodeStore.open(path) as d:
        assert len(d) == 1 and len(d.frames_source) == 4  # type: ignore[arg-type]

    def one_line_error(pattern: str) -> None:
        with pytest.raises(StoreError, match=pattern) as exc:
            EpisodeStore.open(path)
        assert "\n" not in str(exc.value) and str(path) in str(exc.value)

    record = tmp_path / "src.zarr" / "episodes.json"
    original = record.read_text()
    changed = json.loads(original)
    changed["episode_meta"][1] = {"seed": 99}
    record.write_text(json.dumps(changed))
    one_line_error(r"first 2 episodes of its frame source .* changed since this store was built")
    changed = json.loads(original)
    changed["episode_meta"][2] = {"seed": 99}  # an episode it does not index
    record.write_text(json.dumps(changed))
    EpisodeStore.open(path).close()
    fewer = json.loads(original)
    fewer.update(episode_ends=fewer["episode_ends"][:1], episode_meta=fewer["episode_meta"][:1])
    record.write_text(json.dumps(fewer))
    one_line_error(r"first 2 episodes of .* which holds 1; the source changed")
    record.write_text(original)
    EpisodeStore.open(path).close()
    (tmp_path / "src.zarr").rename(tmp_path / "moved.zarr")
    one_line_error(r"its camera frames are rows of the store '../src.zarr' \(.*\), which is missing")
    _source(tmp_path / "src.zarr", "jpeg")  # the same episodes again: another store (its id differs)
    one_line_error(r"its frame source .* was replaced since this store was built")
    shutil.rmtree(tmp_path / "src.zarr")
    (tmp_path / "src.zarr").mkdir()
    one_line_error(r"its frame source .* does not open: .* no zarr.json")
    shutil.rmtree(tmp_path / "src.zarr")
    (tmp_path / "moved.zarr").rename(tmp_path / "src.zarr")
    with EpisodeStore.open(path) as d:  # the original source back in place
        np.testing.assert_array_equal(
            d.get_episode(0)["front"], EpisodeStore.open(tmp_path / "src.zarr").array("front")[[0, 6, 7]]
        )


def test_a_derived_store_refuses_bad_frame_rows_and_sources(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    _source(tmp_path / "src.zarr", "lossless")
    path = tmp_path / "d.zarr"
    lowdim = _lowdim(synthetic_episode(3, HW, 1, EXTRAS), slice(None))
    with pytest.raises(StoreError, match=r"image_hw \(12, 16\) differs from the frame source's \(24, 32\)"):
        EpisodeStore.create(path, meta=META, image_hw=(12, 16), extra_keys=EXTRAS, frames_from=tmp_path / "src.zarr")
    with pytest.raises(StoreError, match="leave image_codec unset"):
        EpisodeStore.create(
            path, meta=META, image_hw=HW, extra_keys=EXTRAS, frames_from=tmp_path / "src.zarr", image_codec="jpeg"
        )
    d = EpisodeStore.create(path, meta=META, image_hw=HW, extra_keys=EXTRAS, frames_from=tmp_path / "src.zarr")
    for rows, pattern in [
        (None, "a derived store needs frame_rows"),
        ([0, 1], r"frame_rows must be \(3,\) integers"),
        ([0.0, 1.0, 2.0], r"frame_rows must be \(3,\) integers"),
        ([0, 1, 20], r"frame_rows must lie in \[0, 20\)"),
        ([-1, 1, 2], r"frame_rows must lie in \[0, 20\)"),
    ]:
        with pytest.raises(InvalidEpisodeError, match=pattern):
            d.add_episode(lowdim, frame_rows=rows)
    with pytest.raises(InvalidEpisodeError, match=r"give frame_rows, not \['front', 'wrist'\]"):
        d.add_episode({**lowdim, "front": np.zeros((3, *HW, 3), np.uint8), "wrist": np.zeros((3, *HW, 3), np.uint8)})
    assert len(d) == 0
    d.add_episode(lowdim, frame_rows=[1, 2, 3])

    def hook(name: str) -> None:
        if name == "write:frame_row":
            raise KeyboardInterrupt

    monkeypatch.setattr(store_mod, "_test_hook", hook)
    with pytest.raises(KeyboardInterrupt):
        d.add_episode(lowdim, frame_rows=[4, 5, 6])
    monkeypatch.setattr(store_mod, "_test_hook", None)
    d.close()
    with EpisodeStore.open(path, "a") as d:  # the interrupted episode is gone, its rows truncated
        assert len(d) == 1 and d.array("front").source_rows.tolist() == [1, 2, 3]
        assert d.add_episode(lowdim, frame_rows=[7, 8, 9]) == 1
        assert d.array("front").source_rows.tolist() == [1, 2, 3, 7, 8, 9]
    _source(tmp_path / "other.zarr", "lossless")
    with pytest.raises(StoreError, match="a derived store indexes exactly one source store"):
        EpisodeStore.create(
            path, meta=META, image_hw=HW, extra_keys=EXTRAS, exist_ok=True, frames_from=tmp_path / "other.zarr"
        )
    with pytest.raises(StoreError, match="a derived store indexes exactly one source store"):
        EpisodeStore.create(path, meta=META, image_hw=HW, extra_keys=EXTRAS, exist_ok=True)
    v1 = tmp_path / "v1.zarr"
    shutil.copytree(Path(__file__).parent / "fixtures" / "store_v1.zarr", v1)
    with pytest.raises(StoreError, match="schema version 1 store: `terdagger store convert` it"):
        EpisodeStore.create(tmp_path / "d1.zarr", meta=META, image_hw=(6, 8), frames_from=v1)


def test_converting_a_derived_store_gives_it_its_own_frames(tmp_path: Path) -> None:
    from terdagger.data.store import convert_store

    _source(tmp_path / "src.zarr", "jpeg")
    with EpisodeStore.create(
        tmp_path / "d.zarr", meta=META, image_hw=HW, extra_keys=EXTRAS, frames_from=tmp_path / "src.zarr"
    ) as d:
        d.add_episode(_lowdim(synthetic_episode(4, HW, 1, EXTRAS), slice(None)), frame_rows=[3, 2, 1, 19])
        want = d.get_episode(0)
    with convert_store(tmp_path / "d.zarr", tmp_path / "own.zarr", "lossless") as own:
        assert own.frames_source is None and own.nbytes_by_key()["front"] > 0
        got = own.get_episode(0)
        assert all(np.array_equal(got[k], want[k]) for k in want)
    shutil.rmtree(tmp_path / "src.zarr")
    with EpisodeStore.open(tmp_path / "own.zarr") as own:  # no longer needs the source
        assert np.array_equal(own.get_episode(0)["wrist"], want["wrist"])


def _correction(seed: int) -> tuple[dict[str, np.ndarray], dict]:
    """A corrections-store episode: a rollout that misses the socket by 4-6 mm, the hand's reposition to 8 cm
    above it, its settle hold and the insertion (as ``collect_corrections`` stores them)."""
    from terdagger.experts.scripted import PHASE_INSERT, PHASE_REPOSITION, PHASE_SETTLE

    n_b, n_rep, n_set, n_ins = 20, 10, 5, 15
    miss, above = [0.5, 0.004 + 0.001 * seed, 0.21], [0.5, 0.0, 0.29]
    pos = np.concatenate(
        [
            np.linspace([0.5, 0.0, 0.30], miss, n_b),
            np.linspace(miss, above, n_rep),
            np.repeat([above], n_set, 0),
            np.linspace(above, [0.5, 0.0, 0.20], n_ins),
        ]
    )  # (T, 3) [m]
    T = len(pos)
    ep = synthetic_episode(T, HW, seed, extra_keys={"base_action": pose_key()}, image_noise=3)
    pose = np.concatenate([pos, np.repeat([[0.0, 1.0, 0.0, 0.0]], T, 0)], 1)  # tool pointing down
    ep.update(ee_pose=pose, action=np.concatenate([pose[1:], pose[-1:]]))
    ep["base_action"] = ep["action"] + np.r_[0, 1e-3, 0, 0, 0, 0, 0]
    phases = [
        np.full(n_b, -1),
        np.full(n_rep, PHASE_REPOSITION),
        np.full(n_set, PHASE_SETTLE),
        np.full(n_ins, PHASE_INSERT),
    ]
    ep["phase"] = np.concatenate(phases).astype(np.int8)
    ep["intervention"] = np.arange(T) >= n_b
    ep["source"] = ep["intervention"].astype(np.int8)
    return ep, {"seed": seed, "n_rollout": n_b, "demo_start": n_rep}


@pytest.mark.parametrize("codec", ["lossless", "jpeg"])
def test_the_dagger_stores_index_the_corrections_frames(tmp_path: Path, codec: str) -> None:
    """build_residual_store / build_corrected_store / build_takeover_store hold no frames: they serve the
    corrections store's, equal to what a store of copies (the builders resuming one) holds, key by key."""
    from terdagger.experiments.dagger import build_corrected_store, build_residual_store, build_takeover_store

    corr = tmp_path / "corrections.zarr"
    extras = {"base_action": pose_key()}
    with EpisodeStore.create(
        corr, meta={"task": "usb", "fps": 50}, image_hw=HW, extra_keys=extras, image_codec=codec
    ) as s:
        for i in range(3):
            s.add_episode(*_correction(i))
    src = EpisodeStore.open(corr)
    for build in (build_residual_store, build_corrected_store, build_takeover_store):
        derived = build(corr, tmp_path / f"{build.__name__}.zarr")
        assert len(derived) == 3 and derived.frames_source is not None
        by_key = derived.nbytes_by_key()
        assert by_key["front"] == by_key["wrist"] == 0 and by_key["frame_row"] < 4096
        copies_path = tmp_path / f"{build.__name__}_copies.zarr"
        added = ("image_hw", "terdagger_version", "schema_version")
        meta = {k: v for k, v in derived.meta.items() if k not in added}
        extra = {k: sp for k, sp in derived.specs.items() if k not in STEP_KEYS}
        EpisodeStore.create(copies_path, meta=meta, image_hw=HW, extra_keys=extra).close()
        copies = build(corr, copies_path)  # resumes the (empty) store of copies: the frames are copied
        assert copies.frames_source is None and copies.nbytes_by_key()["front"] > 0
        rows = derived.array("front").source_rows
        for i in range(3):
            got, want = derived.get_episode(i), copies.get_episode(i)
            assert set(got) == set(want)
            for k in want:
                np.testing.assert_array_equal(got[k], want[k], err_msg=f"{build.__name__} {k}")
            for cam in IMAGES:
                np.testing.assert_array_equal(got[cam], src.array(cam)[rows[derived.episode_slice(i)]])
        if build is build_takeover_store:  # independently: the takeover is the episode's rows from n_rollout on
            for i in range(3):
                n_b = src.episode_meta(i)["n_rollout"]
                for cam in IMAGES:
                    np.testing.assert_array_equal(derived.get_episode(i)[cam], src.get_episode(i)[cam][n_b:])
        derived.close()
        copies.close()
    src.close()


def root_attrs(path: Path) -> dict:
    return json.loads((path / "zarr.json").read_text())["attributes"]["terdagger"]


def test_a_takeover_from_insert_starts_at_the_human_demonstrations_first_insertion_step(tmp_path: Path) -> None:
    """HG-DAgger's tuning variant: the takeover without its retreat and settle hold, from the first insertion step
    after the demonstration's start, as TER-DAgger's X_h (``human_from="insert"``); bad values are refused."""
    from terdagger.experiments.dagger import build_takeover_store
    from terdagger.experts.scripted import PHASE_INSERT

    corr = tmp_path / "corrections.zarr"
    with EpisodeStore.create(corr, meta={"task": "usb", "fps": 50}, image_hw=HW,
                             extra_keys={"base_action": pose_key()}) as s:  # fmt: skip
        for i in range(2):
            s.add_episode(*_correction(i))
    whole = build_takeover_store(corr, tmp_path / "whole.zarr")
    trimmed = build_takeover_store(corr, tmp_path / "trimmed.zarr", takeover_from="insert")
    assert trimmed.meta["takeover_from"] == "insert" and "takeover_from" not in whole.meta
    with EpisodeStore.open(corr) as src:
        for i in range(2):
            ep = src.get_episode(i)
            first = int(np.flatnonzero(ep["phase"] == PHASE_INSERT)[0])  # 20 + 10 + 5 in _correction
            assert first == 35
            got, all_of_it = trimmed.get_episode(i), whole.get_episode(i)
            assert len(all_of_it["action"]) == len(ep["action"]) - 20 and len(got["action"]) == len(ep["action"]) - first
            np.testing.assert_array_equal(got["action"], ep["action"][first:])
            np.testing.assert_array_equal(got["front"], ep["front"][first:])
            assert (got["phase"] == PHASE_INSERT).all()
    with pytest.raises(ValueError, match="takeover_from must be one of"):
        build_takeover_store(corr, tmp_path / "bad.zarr", takeover_from="approach")
    assert not (tmp_path / "bad.zarr").exists()
