"""The episode store's image codecs (schema version 2): lossless / JPEG / WebP round trips against the source
frames, random access, appends that leave earlier frames alone, schema version 1 stores, ``convert_store`` and its
crash safety, the recorded settings and the errors for a malformed or unknown codec.

The schema version 1 fixture ``tests/fixtures/store_v1.zarr`` was written by the store code before schema 2
(terdagger at commit 2537ebc^), as :func:`v1_episode` describes. To make it again::

    mkdir /tmp/old && git archive 2537ebc^ src/terdagger | tar -x -C /tmp/old
    PYTHONPATH=/tmp/old/src python - <<'EOF'
    from terdagger.data import EpisodeStore, pose_key
    from terdagger.data.synthetic import synthetic_episode
    extras = {"base_action": pose_key("base policy action")}
    meta = {"task": "usb", "fps": 50, "seed": 3}
    with EpisodeStore.create("tests/fixtures/store_v1.zarr", meta, (6, 8), extra_keys=extras) as s:
        for i, T in enumerate([5, 3]):
            s.add_episode(synthetic_episode(T, (6, 8), seed=i, extra_keys=extras, image_noise=3), {"seed": i})
    EOF
    rm tests/fixtures/store_v1.zarr/.writer.lock
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from terdagger.data import SCHEMA_VERSION, EpisodeStore, InvalidEpisodeError, StoreError, pose_key
from terdagger.data import image_codec as codec_mod
from terdagger.data import store as store_mod
from terdagger.data.image_codec import FRAMES_PER_SHARD, ImageCodec
from terdagger.data.store import convert_store
from terdagger.data.synthetic import synthetic_episode

HW = (48, 64)
META = {"task": "usb", "fps": 50, "seed": 3}
EXTRAS = {"base_action": pose_key("base policy action")}
IMAGES = ("front", "wrist")
V1_FIXTURE = Path(__file__).parent / "fixtures" / "store_v1.zarr"
V1_HW, V1_LENGTHS = (6, 8), (5, 3)

# Measured on these synthetic frames (noise +/-3 grey levels, 48x64, 18 sequences of 3-70 frames): JPEG 90
# (4:4:4) 41.1-41.2 dB, max error 15; WebP 90 (always 4:2:0) 33.6-35.2 dB, max error 113 (chroma on the red
# block's edges); JPEG 80 40.5 dB, max error 20. The bounds leave ~0.6 dB and a few grey levels.
BOUNDS = {"jpeg": (40.5, 20), "webp": (33.0, 125)}  # codec -> (min PSNR [dB], max |error| [grey levels])
JPEG80_BOUNDS = {"jpeg": (39.9, 26)}
# Rendered frames (usb, default camera noise, 120x160, seeds 5-7): JPEG 90 40.7-40.8 dB, max error 24-35;
# WebP 90 39.2-40.8 dB, max error 31-37.
RENDER_BOUNDS = {"jpeg": (40.0, 42), "webp": (38.5, 45)}


def v1_episode(i: int) -> dict[str, np.ndarray]:
    """Episode ``i`` of the schema version 1 fixture."""
    return synthetic_episode(V1_LENGTHS[i], V1_HW, seed=i, extra_keys=EXTRAS, image_noise=3)


def episode(T: int, seed: int) -> dict[str, np.ndarray]:
    return synthetic_episode(T, HW, seed, extra_keys=EXTRAS, image_noise=3)


def psnr(got: np.ndarray, want: np.ndarray) -> float:
    mse = np.mean((got.astype(np.float64) - want.astype(np.float64)) ** 2)
    return float("inf") if mse == 0 else float(10 * np.log10(255.0**2 / mse))


def check_frames(got: np.ndarray, want: np.ndarray, codec: str, bounds=BOUNDS) -> tuple[float, int]:
    assert got.dtype == np.uint8 and got.shape == want.shape
    if codec == "lossless":
        np.testing.assert_array_equal(got, want)
        return float("inf"), 0
    p, err = psnr(got, want), int(np.abs(got.astype(np.int16) - want.astype(np.int16)).max())
    min_psnr, max_err = bounds[codec]
    assert p >= min_psnr and err <= max_err, (codec, p, err)
    assert err > 0  # lossy: a codec that stored the frames raw would be a bug in the layout
    return p, err


def make_store(path: Path, codec: str, lengths=(40, 70, 30)) -> tuple[EpisodeStore, list[dict]]:
    eps = [episode(T, seed=i) for i, T in enumerate(lengths)]
    store = EpisodeStore.create(path, meta=META, image_hw=HW, extra_keys=EXTRAS, image_codec=codec)
    for i, ep in enumerate(eps):
        store.add_episode(ep, {"seed": i})
    return store, eps


def assert_lowdim_exact(got: dict, want: dict, store: EpisodeStore) -> None:
    for k, v in want.items():
        if k in IMAGES:
            continue
        assert got[k].dtype == np.dtype(store.specs[k].dtype), k
        np.testing.assert_array_equal(got[k], np.asarray(v).astype(store.specs[k].dtype), err_msg=k)


def root_attrs(path: Path) -> dict:
    return json.loads((path / "zarr.json").read_text())["attributes"]["terdagger"]


def edit_root_attrs(path: Path, edit) -> None:
    doc = json.loads((path / "zarr.json").read_text())
    edit(doc["attributes"]["terdagger"])
    (path / "zarr.json").write_text(json.dumps(doc))


# ---------------------------------------------------------------------------- round trips
@pytest.mark.parametrize("codec", ["lossless", "jpeg", "webp"])
def test_round_trip_per_codec(tmp_path: Path, codec: str) -> None:
    store, eps = make_store(tmp_path / "s.zarr", codec)
    store.close()
    with EpisodeStore.open(tmp_path / "s.zarr") as r:
        assert r.image_codec == ImageCodec.parse(codec) and r.schema_version == SCHEMA_VERSION == 2
        for i, ep in enumerate(eps):
            got = r.get_episode(i)
            assert_lowdim_exact(got, ep, r)  # every non-image key bit-exact, whatever the codec
            for cam in IMAGES:
                check_frames(got[cam], ep[cam], codec)
            assert r.episode_meta(i) == {"seed": i}
        r.verify(images=True)
        steps = sum(len(ep["ee_pose"]) for ep in eps)
        shards = sorted((r.path / "data" / "front" / "c").iterdir())
        if codec == "lossless":
            assert r.array("front").chunks == (store_mod.IMAGE_CHUNK_STEPS, *HW, 3)
            assert len(shards) == -(-steps // store_mod.IMAGE_CHUNK_STEPS)
        else:  # one frame per inner chunk, FRAMES_PER_SHARD frames per file
            assert r.array("front").chunks == (1, *HW, 3)
            assert len(shards) == -(-steps // FRAMES_PER_SHARD)
            raw = 2 * steps * HW[0] * HW[1] * 3
            assert sum(r.nbytes_by_key()[c] for c in IMAGES) < raw / 5


@pytest.mark.parametrize("codec", ["jpeg", "webp"])
def test_rendered_frames_within_the_measured_error(tmp_path: Path, codec: str) -> None:
    """Frames the simulator renders (default camera noise, the cpu profile's 120x160) through each lossy codec."""
    from terdagger.sim import InsertionEnv

    env = InsertionEnv("usb", image_hw=(120, 160))
    obs, _ = env.reset(seed=5)
    frames = {cam: [obs[cam]] for cam in IMAGES}
    for _ in range(5):
        obs, *_ = env.step(obs["ee_pose"] + np.r_[0, 0, -2e-3, 0, 0, 0, 0])
        for cam in IMAGES:
            frames[cam].append(obs[cam])
    env.close()
    ep = synthetic_episode(6, (120, 160), seed=0)
    ep.update({cam: np.stack(v) for cam, v in frames.items()})
    with EpisodeStore.create(tmp_path / "r.zarr", meta=META, image_hw=(120, 160), image_codec=codec) as s:
        s.add_episode(ep)
        got = s.get_episode(0)
    for cam in IMAGES:
        check_frames(got[cam], ep[cam], codec, RENDER_BOUNDS)


@pytest.mark.parametrize("codec", ["lossless", "jpeg"])
def test_random_access_equals_the_full_read(tmp_path: Path, codec: str) -> None:
    store, _ = make_store(tmp_path / "s.zarr", codec)
    for cam in IMAGES:
        a = store.array(cam)
        full = a[:]
        assert full.shape == (140, *HW, 3)
        for i in np.random.default_rng(0).integers(0, 140, 25):
            np.testing.assert_array_equal(a[int(i)], full[i])
        for idx in ([139, 0, 64, 64, 63], np.arange(10, 130, 7), slice(60, 70), slice(130, 5, -9)):
            np.testing.assert_array_equal(a[idx], full[idx])
        np.testing.assert_array_equal(a[-1, 3:5], full[-1, 3:5])
        for i in range(len(store)):
            np.testing.assert_array_equal(store.get_episode(i, keys=[cam])[cam], full[store.episode_slice(i)])
    store.close()


@pytest.mark.parametrize("codec", ["jpeg", "webp"])
def test_appending_never_reencodes_earlier_frames(tmp_path: Path, codec: str, monkeypatch) -> None:
    """An append into a half-full shard encodes only the new frames; the earlier ones read back bit for bit."""
    store, eps = make_store(tmp_path / "s.zarr", codec, lengths=(40,))  # shard 0 holds frames 0-39 of 64
    before = {cam: store.array(cam)[:] for cam in IMAGES}
    encoded: list[int] = []
    real = codec_mod.encode_frame

    def counting(img, fmt, quality):
        encoded.append(1)
        return real(img, fmt, quality)

    monkeypatch.setattr(codec_mod, "encode_frame", counting)
    store.add_episode(episode(50, seed=1))  # fills shard 0 (24 frames) and starts shard 1 (26)
    assert len(encoded) == 2 * 50
    store.close()
    with EpisodeStore.open(tmp_path / "s.zarr") as r:
        for cam in IMAGES:
            np.testing.assert_array_equal(r.array(cam)[:40], before[cam])
            check_frames(r.get_episode(1)[cam], episode(50, seed=1)[cam], codec)


# ---------------------------------------------------------------------------- schema version 1
def test_a_version_1_store_opens_reads_and_appends_as_before(tmp_path: Path) -> None:
    path = tmp_path / "v1.zarr"
    shutil.copytree(V1_FIXTURE, path)
    assert root_attrs(path)["schema_version"] == 1 and "image_codec" not in root_attrs(path)
    with EpisodeStore.open(path) as r:
        assert r.schema_version == 1 and r.image_codec == ImageCodec("lossless") and len(r) == 2
        assert r.meta["schema_version"] == 1 and r.meta["seed"] == 3
        for i in range(2):
            got, want = r.get_episode(i), v1_episode(i)
            assert_lowdim_exact(got, want, r)
            for cam in IMAGES:
                np.testing.assert_array_equal(got[cam], want[cam])
    with pytest.raises(StoreError, match="store convert"):
        EpisodeStore.create(path, meta=META, image_hw=V1_HW, extra_keys=EXTRAS, exist_ok=True, image_codec="jpeg")
    extra = synthetic_episode(4, V1_HW, seed=9, extra_keys=EXTRAS, image_noise=3)
    with EpisodeStore.create(path, meta=META, image_hw=V1_HW, extra_keys=EXTRAS, exist_ok=True) as s:
        assert s.add_episode(extra, {"seed": 9}) == 2
    assert json.loads((path / "episodes.json").read_text())["schema_version"] == 1  # it stays a version 1 store
    assert root_attrs(path)["schema_version"] == 1
    with EpisodeStore.open(path) as r:
        assert len(r) == 3 and r.schema_version == 1
        np.testing.assert_array_equal(r.get_episode(2)["front"], extra["front"])
        np.testing.assert_array_equal(r.get_episode(0)["wrist"], v1_episode(0)["wrist"])
    out = convert_store(path, tmp_path / "v2.zarr", "lossless")
    with out:  # the same store at version 2, bit for bit
        assert out.schema_version == 2 and root_attrs(out.path)["image_codec"]["type"] == "lossless"
        with EpisodeStore.open(path) as r:
            for i in range(3):
                got, want = out.get_episode(i), r.get_episode(i)
                assert all(np.array_equal(got[k], want[k]) for k in want)


# ---------------------------------------------------------------------------- convert_store
def test_convert_both_directions(tmp_path: Path) -> None:
    store, eps = make_store(tmp_path / "raw.zarr", "lossless", lengths=(30, 50))
    store.close()
    with convert_store(tmp_path / "raw.zarr", tmp_path / "jpg.zarr", ImageCodec("jpeg", 80)) as jpg:
        assert jpg.image_codec == ImageCodec("jpeg", 80) and jpg.meta == EpisodeStore.open(tmp_path / "raw.zarr").meta
        for i, ep in enumerate(eps):
            got = jpg.get_episode(i)
            assert_lowdim_exact(got, ep, jpg)
            assert jpg.episode_meta(i) == {"seed": i}
            for cam in IMAGES:
                check_frames(got[cam], ep[cam], "jpeg", JPEG80_BOUNDS)
        decoded = [jpg.get_episode(i) for i in range(2)]
    with convert_store(tmp_path / "jpg.zarr", tmp_path / "back.zarr", "lossless") as back:
        assert back.image_codec == ImageCodec("lossless")
        for i in range(2):  # lossless keeps the JPEG's frames exactly (its losses included)
            got = back.get_episode(i)
            assert all(np.array_equal(got[k], decoded[i][k]) for k in got)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["back.zarr", "jpg.zarr", "raw.zarr"]


def test_convert_onto_itself_and_existing_destinations(tmp_path: Path) -> None:
    store, eps = make_store(tmp_path / "s.zarr", "lossless", lengths=(20,))
    store.close()
    (tmp_path / "other.zarr").mkdir()
    (tmp_path / "other.zarr" / "notes.txt").write_text("not a store")
    with pytest.raises(StoreError, match="already exists; pass overwrite"):
        convert_store(tmp_path / "s.zarr", tmp_path / "s.zarr", "jpeg")
    with pytest.raises(StoreError, match="not an episode store .* refusing"):
        convert_store(tmp_path / "s.zarr", tmp_path / "other.zarr", "jpeg", overwrite=True)
    assert (tmp_path / "other.zarr" / "notes.txt").read_text() == "not a store"
    with EpisodeStore.open(tmp_path / "s.zarr", "a"):  # a writer holds it: not replaced under its feet
        with pytest.raises(StoreError, match="open for appending by another process"):
            convert_store(tmp_path / "s.zarr", tmp_path / "s.zarr", "jpeg", overwrite=True)
    with convert_store(tmp_path / "s.zarr", tmp_path / "s.zarr", "webp", overwrite=True) as s:
        assert s.image_codec.type == "webp" and len(s) == 1
        check_frames(s.get_episode(0)["front"], eps[0]["front"], "webp")
        assert_lowdim_exact(s.get_episode(0), eps[0], s)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["other.zarr", "s.zarr"]  # nothing left aside


@pytest.mark.parametrize("stage", ["convert:episode:0", "convert:episode:1", "convert:before_rename"])
def test_an_exception_mid_conversion_leaves_nothing_or_the_old_store(tmp_path: Path, monkeypatch, stage: str) -> None:
    store, eps = make_store(tmp_path / "src.zarr", "lossless", lengths=(10, 12))
    store.close()
    old, _ = make_store(tmp_path / "old.zarr", "jpeg", lengths=(7,))
    old.close()
    old_front = EpisodeStore.open(tmp_path / "old.zarr").get_episode(0)["front"]

    def hook(name: str) -> None:
        if name == stage:
            raise KeyboardInterrupt

    monkeypatch.setattr(store_mod, "_test_hook", hook)
    with pytest.raises(KeyboardInterrupt):
        convert_store(tmp_path / "src.zarr", tmp_path / "new.zarr", "jpeg")
    with pytest.raises(KeyboardInterrupt):
        convert_store(tmp_path / "src.zarr", tmp_path / "old.zarr", "webp", overwrite=True)
    monkeypatch.setattr(store_mod, "_test_hook", None)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old.zarr", "src.zarr"]  # no new store, no temporaries
    with EpisodeStore.open(tmp_path / "old.zarr") as o:  # the old destination, intact
        assert len(o) == 1 and o.image_codec == ImageCodec("jpeg")
        np.testing.assert_array_equal(o.get_episode(0)["front"], old_front)
    with EpisodeStore.open(tmp_path / "src.zarr") as s:
        assert len(s) == 2 and np.array_equal(s.get_episode(1)["wrist"], eps[1]["wrist"])


# ---------------------------------------------------------------------------- metadata and errors
def test_open_or_create_gives_a_new_store_the_codec_and_an_existing_one_keeps_its_own(tmp_path: Path) -> None:
    path = tmp_path / "s.zarr"
    with EpisodeStore.open_or_create(path, meta=META, image_hw=HW, extra_keys=EXTRAS, image_codec="lossless") as s:
        s.add_episode(episode(3, 0), {"seed": 0})
    with EpisodeStore.open_or_create(path, meta=META, image_hw=HW, extra_keys=EXTRAS, image_codec="jpeg") as s:
        assert s.image_codec == ImageCodec("lossless") and len(s) == 1  # resumed, not re-encoded
        s.add_episode(episode(4, 1), {"seed": 1})
    with EpisodeStore.open(path) as r:
        assert len(r) == 2 and np.array_equal(r.get_episode(1)["front"], episode(4, 1)["front"])  # lossless
    with pytest.raises(StoreError, match="meta"):  # the rest of create(exist_ok=True)'s checks still apply
        EpisodeStore.open_or_create(path, meta={**META, "seed": 4}, image_hw=HW, extra_keys=EXTRAS)
    new = EpisodeStore.open_or_create(tmp_path / "n.zarr", meta=META, image_hw=HW, image_codec=ImageCodec("webp", 70))
    with new:
        assert new.image_codec == ImageCodec("webp", 70) and root_attrs(new.path)["image_codec"]["quality"] == 70


def test_codec_settings_are_recorded(tmp_path: Path) -> None:
    with EpisodeStore.create(tmp_path / "j.zarr", meta=META, image_hw=HW, image_codec=ImageCodec("jpeg", 75)):
        pass
    attrs = root_attrs(tmp_path / "j.zarr")
    assert attrs["schema_version"] == 2 and isinstance(attrs["store_id"], str) and len(attrs["store_id"]) == 32
    assert attrs["image_codec"] == {
        "type": "jpeg",
        "quality": 75,
        "library": "pillow",
        "subsampling": "4:4:4",
        "frames_per_chunk": 1,
        "frames_per_shard": FRAMES_PER_SHARD,
    }
    array_meta = json.loads((tmp_path / "j.zarr" / "data" / "front" / "zarr.json").read_text())
    (sharding,) = array_meta["codecs"]
    assert sharding["configuration"]["codecs"] == [
        {"name": "terdagger.frame", "configuration": {"format": "jpeg", "quality": 75}}
    ]
    lowdim = json.loads((tmp_path / "j.zarr" / "data" / "ee_pose" / "zarr.json").read_text())
    assert "terdagger.frame" not in json.dumps(lowdim)  # only images are ever lossy
    with EpisodeStore.create(tmp_path / "l.zarr", meta=META, image_hw=HW, image_codec="lossless"):
        pass
    assert root_attrs(tmp_path / "l.zarr")["image_codec"] == {
        "type": "lossless",
        "compressor": "blosc-zstd-3-bitshuffle",
    }


@pytest.mark.parametrize(
    ("edit", "pattern"),
    [
        (lambda a: a.update(image_codec="jpeg"), r"malformed image_codec attribute 'jpeg'"),
        (lambda a: a.update(image_codec={"quality": 90}), r"malformed image_codec attribute"),
        (lambda a: a.update(image_codec={"type": "avif", "quality": 50}), r"unknown image codec 'avif'; this terd"),
        (lambda a: a["image_codec"].update(quality=0), r"quality must be an int in 1\.\.100, got 0"),
        (lambda a: a["image_codec"].update(quality="high"), r"quality must be an int in 1\.\.100, got 'high'"),
        (lambda a: a.pop("image_codec"), r"schema version 2 store without an image_codec attribute"),
        (lambda a: a.update(image_codec={"type": "lossless"}), r"attribute says lossless but array data/front"),
        (lambda a: a["image_codec"].update(quality=50), r"image_codec attribute .* but array data/front is jpeg 90"),
    ],
)
def test_a_malformed_or_unknown_codec_is_one_store_error_line(tmp_path: Path, edit, pattern: str) -> None:
    store, _ = make_store(tmp_path / "s.zarr", "jpeg", lengths=(3,))
    store.close()
    edit_root_attrs(tmp_path / "s.zarr", edit)
    for mode in ("r", "a"):
        with pytest.raises(StoreError, match=pattern) as exc:
            EpisodeStore.open(tmp_path / "s.zarr", mode)
        assert "\n" not in str(exc.value) and str(tmp_path / "s.zarr") in str(exc.value)


def test_bad_codec_choices_are_refused(tmp_path: Path) -> None:
    for bad, pattern in [
        ("avif", r"unknown image codec 'avif'; valid: lossless, jpeg, webp"),
        (3, r"image_codec must be an ImageCodec or one of"),
    ]:
        with pytest.raises(StoreError, match=pattern):
            EpisodeStore.create(tmp_path / "x.zarr", meta=META, image_hw=HW, image_codec=bad)  # type: ignore[arg-type]
        assert not (tmp_path / "x.zarr").exists()
    for quality in (0, 101, 9.5, True):
        with pytest.raises(StoreError, match="quality must be an int in 1..100"):
            ImageCodec("jpeg", quality)  # type: ignore[arg-type]
    assert ImageCodec.parse("lossless", 50) == ImageCodec("lossless") and ImageCodec("lossless").quality is None
    assert ImageCodec.parse(None) == ImageCodec("lossless") and ImageCodec.parse("webp").quality == 90


def test_a_zarr_without_the_codec_reports_one_line(tmp_path: Path, monkeypatch) -> None:
    """An array whose codec zarr cannot build (e.g. read by a zarr that lacks terdagger's) is one StoreError."""
    store, _ = make_store(tmp_path / "s.zarr", "jpeg", lengths=(3,))
    store.close()
    meta_file = tmp_path / "s.zarr" / "data" / "wrist" / "zarr.json"
    meta_file.write_text(meta_file.read_text().replace('"terdagger.frame"', '"terdagger.nope"'))
    with pytest.raises(StoreError, match=r"cannot open array data/wrist") as exc:
        EpisodeStore.open(tmp_path / "s.zarr")
    assert "\n" not in str(exc.value)


def test_a_lossy_store_refuses_frame_rows(tmp_path: Path) -> None:
    store, _ = make_store(tmp_path / "s.zarr", "jpeg", lengths=(3,))
    with pytest.raises(InvalidEpisodeError, match="frame_rows is for a derived store"):
        store.add_episode(episode(3, 1), frame_rows=np.arange(3))
    store.close()


# ---------------------------------------------------------------------------- the command line
def test_collect_lossless_then_store_convert_end_to_end(tmp_path: Path, capsys) -> None:
    """`terdagger collect --image-codec lossless` records every pixel; `terdagger store convert` rewrites it."""
    from terdagger.cli import main

    raw = tmp_path / "raw.zarr"
    argv = ["collect", "--task", "usb", "--episodes", "1", "--out", str(raw), "--image-size", "48x64"]
    assert main([*argv, "--image-codec", "lossless"]) == 0
    with EpisodeStore.open(raw) as r:
        assert r.image_codec == ImageCodec("lossless") and root_attrs(raw)["image_codec"]["type"] == "lossless"
        ep = r.get_episode(0)
    assert main([*argv, "--image-codec", "jpeg"]) == 0  # resuming keeps the store's own codec: nothing to add
    assert EpisodeStore.open(raw).image_codec == ImageCodec("lossless")
    capsys.readouterr()
    out = tmp_path / "small.zarr"
    assert main(["store", "convert", str(raw), "--out", str(out), "--codec", "webp", "--quality", "70"]) == 0
    printed = capsys.readouterr().out.strip()
    assert printed.startswith(f"{out}: 1 episodes, {len(ep['action'])} steps") and "'webp'" in printed
    with EpisodeStore.open(out) as s:
        assert s.image_codec == ImageCodec("webp", 70) and s.meta == {**EpisodeStore.open(raw).meta}
        got = s.get_episode(0)
        assert_lowdim_exact(got, ep, s)
        assert psnr(got["front"], ep["front"]) > 30  # rendered frames at WebP 70
    assert main(["store", "convert", str(out), "--out", str(out), "--codec", "lossless", "--overwrite"]) == 0
    with EpisodeStore.open(out) as s:
        assert s.image_codec == ImageCodec("lossless") and np.array_equal(s.get_episode(0)["front"], got["front"])


# ---------------------------------------------------------------------------- the fast frame reader
@pytest.mark.parametrize("codec", ["lossless", "jpeg", "webp"])
def test_the_frame_reader_reads_what_zarr_reads_and_follows_rewritten_shards(tmp_path: Path, codec: str) -> None:
    """``FrameReader`` (the training sampler's path for lossy frames) gives zarr's frames, across shards and in a
    shard that an append rewrote after the reader had cached its index; a lossless array is left to zarr."""
    from terdagger.data.frame_reader import FrameReader

    store, _ = make_store(tmp_path / "s.zarr", codec, lengths=(40,))  # shard 0 holds frames 0-39 of 64
    z = store.array("front").zarr
    reader = FrameReader.of(z)
    if codec == "lossless":
        assert reader is None
        store.close()
        return
    assert reader is not None and reader.frames_per_shard == FRAMES_PER_SHARD
    np.testing.assert_array_equal(reader.read([39, 0, 5]), z[:40][[39, 0, 5]])
    store.add_episode(episode(100, seed=1))  # rewrites shard 0 (frames 40-63) and writes shards 1 and 2
    z = store.array("front").zarr
    full = np.asarray(z[:140])
    rows = np.array([63, 40, 0, 64, 139, 100, 39])
    np.testing.assert_array_equal(reader.read(rows), full[rows])
    np.testing.assert_array_equal(store.array("front")[rows], full[rows])
    store.close()


def test_a_damaged_shard_index_is_one_store_error_line(tmp_path: Path) -> None:
    from terdagger.data.frame_reader import FrameReader

    store, _ = make_store(tmp_path / "s.zarr", "jpeg", lengths=(40,))
    reader = FrameReader.of(store.array("front").zarr)
    assert reader is not None
    shard = reader.shard_dir / "0" / "0" / "0" / "0"
    raw = bytearray(shard.read_bytes())
    raw[-10] ^= 0xFF  # a byte of the index
    shard.write_bytes(bytes(raw))
    with pytest.raises(StoreError, match=r"shard's index fails its checksum") as err:
        reader.read([3])
    assert "\n" not in str(err.value)
    store.close()
