"""LeRobot datasets through the RLDS pipeline: the rig's v3.0 export, third-party v3.0 and v2.1 layouts, errors."""
import dataclasses
import fractions
import io
import json
import shutil

import jax
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from mla_jax.data import DataConfig, DataError, DatasetConfig, dataset_statistics, make_dataset, reader, synthetic
from mla_jax.data import standardize as std
from mla_jax.data.lerobot import LeRobotDataset, VideoOptions, write_lerobot_dataset
from mla_jax.data.normalization import unnormalize
from mla_jax.data.registry import get_spec, lerobot_spec
from mla_jax.tokenizers import TextTokenizer

FRAMES, IMG, PTS, FPS = 16, 16, 64, 10
TOKENIZER = TextTokenizer.byte_level()
IMAGE_TOL = 2.5 / 255  # H.264 4:4:4 at crf 0: RGB -> YUV -> RGB rounding only
THIRD_PARTY_LENGTHS = (12, 9, 15)
TASKS = ("push the red block", "open the drawer")


def _rig_episodes():
    eps = [synthetic.episode(FRAMES, image_size=IMG, num_points=PTS, seed=i, instruction=f"push episode {i}")
           for i in range(4)]
    rng = np.random.default_rng(0)
    for ep in eps:  # colour (the synthetic frames are grey, which H.264 keeps exactly) and a wrist camera
        obs = ep["observation"]
        obs["image"][:, :4, :4] = rng.integers(0, 256, (FRAMES, 4, 4, 3), dtype=np.uint8)
        obs["wrist_image"] = np.stack([255 - obs["image"][..., 0], obs["image"][..., 1] // 2,
                                       np.full_like(obs["image"][..., 2], 90)], -1)
    return eps


@pytest.fixture(scope="module")
def rig_pair(tmp_path_factory):
    """(RLDS dir, LeRobot root) of the same four synthetic rig episodes, wrist camera included."""
    root = tmp_path_factory.mktemp("rig")
    rlds = synthetic.write_rig_dataset(root, "push", episodes=_rig_episodes(), image_size=IMG, num_points=PTS)
    lerobot = write_lerobot_dataset(_rig_episodes(), root / "export", "mla_rig_push", image_hw=(IMG, IMG),
                                    num_points=PTS, fps=FPS, task="push")
    return rlds, lerobot


def _config(path, tmp_path, name="mla_rig_push", **kw):
    return DataConfig(datasets=(DatasetConfig(name, str(path)),), stats_cache_dir=str(tmp_path / "stats"), **kw)


def _batches(cfg, stage="post", **kw):
    args = dict(split="train", batch_size=4, seed=0, text_tokenizer=TOKENIZER, image_size=24, num_points=32,
                num_arms=1, action_horizon=2, stage=stage, process_index=0, process_count=1, shuffle=False,
                repeat=False)
    args.update(kw)
    return list(make_dataset(cfg, **args))


# ---------------------------------------------------------------- (a) the rig's export


def test_rig_export_gives_the_rlds_samples(rig_pair, tmp_path):
    rlds, lerobot = rig_pair
    assert (lerobot / "meta" / "info.json").is_file() and lerobot.name == "lerobot"
    stats_a = dataset_statistics(_config(rlds, tmp_path / "a"))["mla_rig_push"]
    stats_b = dataset_statistics(_config(lerobot, tmp_path / "b"))["mla_rig_push"]
    assert stats_a.num_episodes == stats_b.num_episodes == 4
    for field in ("low", "high", "q01", "q99", "mean", "std"):
        np.testing.assert_array_equal(getattr(stats_a.action, field), getattr(stats_b.action, field))
        np.testing.assert_array_equal(getattr(stats_a.state, field), getattr(stats_b.state, field))
    a = _batches(_config(rlds, tmp_path / "a"), wrist_image=True)
    b = _batches(_config(lerobot, tmp_path / "b"), wrist_image=True)
    assert len(a) == len(b) == 3  # 4 episodes x 3 keyframe anchors, batch 4
    images = {"observation.image", "observation.wrist_image", "future.image"}
    for x, y in zip(a, b):
        assert x.observation.wrist_image_present.all() and y.observation.wrist_image_present.all()
        flat_x, tree_x = jax.tree_util.tree_flatten_with_path(x)
        flat_y, tree_y = jax.tree_util.tree_flatten_with_path(y)
        assert tree_x == tree_y
        for (path, vx), (_, vy) in zip(flat_x, flat_y):
            name = ".".join(str(getattr(p, "name", p)) for p in path)
            if name in images:
                np.testing.assert_allclose(vx, vy, atol=IMAGE_TOL, rtol=0, err_msg=name)
            else:
                np.testing.assert_array_equal(vx, vy, err_msg=name)


def test_rig_export_layout_and_metadata(rig_pair):
    from mla_jax.sim import make_demos

    _, root = rig_pair
    info = json.loads((root / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == FPS and info["total_episodes"] == 4
    assert info["total_frames"] == 4 * FRAMES and info["splits"] == {"train": "0:4"}
    f = info["features"]
    assert f["observation.images.main"]["dtype"] == "video" and f["observation.images.main"]["shape"] == [IMG, IMG, 3]
    assert f["observation.images.wrist"]["info"]["video.codec"] == "h264"
    assert f["observation.point_cloud"]["shape"] == [PTS, 3] and f["observation.depth"]["shape"] == [IMG, IMG]
    assert f["observation.tactile"]["shape"] == [1, 12] and f["action"]["shape"] == [7]
    for key in ("observation.state", "observation.fingertip_pos", "observation.intrinsics", "observation.extrinsics",
                "observation.joint_vel", "timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert key in f, key
    assert len(list((root / "videos" / "observation.images.main").rglob("*.mp4"))) == 1  # episodes concatenated
    episodes = pq.read_table(next((root / "meta" / "episodes").rglob("*.parquet"))).to_pydict()
    assert episodes["episode_metadata/seed"] == [0, 1, 2, 3] and episodes["length"] == [FRAMES] * 4
    assert episodes["videos/observation.images.main/from_timestamp"] == [i * FRAMES / FPS for i in range(4)]
    assert episodes["dataset_from_index"] == [i * FRAMES for i in range(4)]
    tasks = pq.read_table(root / "meta" / "tasks.parquet")
    assert tasks.column("task").to_pylist() == [f"push episode {i}" for i in range(4)]
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]  # as pandas writes LeRobot's
    stats = json.loads((root / "meta" / "stats.json").read_text())
    assert np.shape(stats["observation.images.main"]["mean"]) == (3, 1, 1) and stats["action"]["count"] == [64]
    rig = json.loads((root / "meta" / "mla_rig.json").read_text())
    assert rig["wrist_image_present"] is True and rig["num_episodes"] == 4 and rig["task"] == "push"
    assert make_demos.dataset_seeds(root, "push").tolist() == [0, 1, 2, 3]
    # parquet arrays round-trip exactly, frames within the codec's tolerance (raw episodes, no resizing)
    ds = LeRobotDataset(root, "mla_rig_push", get_spec("mla_rig_push"))
    src = _rig_episodes()[2]
    ep = std.standardize(ds.read_episode(2, ds.plan(std.step_keys(get_spec("mla_rig_push"), wrist_image=True))),
                         "mla_rig_push")
    for key in ("state", "depth", "point_cloud", "tactile", "fingertip_pos", "intrinsics", "extrinsics"):
        np.testing.assert_array_equal(getattr(ep, key), src["observation"][key], err_msg=key)
    np.testing.assert_array_equal(ep.action, src["action"])
    for key in ("image", "wrist_image"):
        assert np.abs(getattr(ep, key).astype(int) - src["observation"][key]).max() <= 2, key
    assert ep.instruction == "push episode 2" and ep.num_arms == 1


def test_writer_rolls_files_and_refuses_to_overwrite(tmp_path):
    eps = [synthetic.episode(FRAMES, image_size=IMG, num_points=PTS, seed=i) for i in range(3)]
    root = write_lerobot_dataset(eps, tmp_path, "mla_rig_roll", image_hw=(IMG, IMG), num_points=PTS, fps=FPS,
                                 data_file_mb=1e-6, video_file_mb=1e-6, chunks_size=2,
                                 video=VideoOptions(pix_fmt="yuv420p", crf=10))
    assert sorted(str(p.relative_to(root)) for p in (root / "data").rglob("*.parquet")) == [
        "data/chunk-000/file-000.parquet", "data/chunk-000/file-001.parquet", "data/chunk-001/file-000.parquet"]
    assert len(list((root / "videos").rglob("*.mp4"))) == 3
    assert not (root / "videos" / "observation.images.wrist").exists()  # no wrist camera recorded
    ds = LeRobotDataset(root, "mla_rig_roll", get_spec("mla_rig_roll"))
    ep = ds.read_episode(2, ds.plan(["observation/image", "action"]))
    assert np.abs(ep["steps"]["observation"]["image"].astype(int) - eps[2]["observation"]["image"]).max() <= 3
    with pytest.raises(FileExistsError):
        write_lerobot_dataset(eps, tmp_path, "mla_rig_roll", image_hw=(IMG, IMG), num_points=PTS)
    with pytest.raises(ValueError, match="no episodes"):
        write_lerobot_dataset([], tmp_path, "mla_rig_none", image_hw=(IMG, IMG), num_points=PTS)
    assert not list(tmp_path.glob("mla_rig_none/.lerobot.tmp-*"))  # the temporary directory is gone


# ---------------------------------------------------------------- third-party layouts


def _frame(episode: int, t: int) -> np.ndarray:
    """A third-party frame: one colour per (episode, frame), a stripe for texture."""
    img = np.zeros((IMG, IMG, 3), np.uint8)
    img[...] = (40 * episode + 5 * t) % 200, (7 * t) % 256, 100 + 50 * episode
    img[:, 3] = 255
    return img


def _third_party_arrays(seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for e, n in enumerate(THIRD_PARTY_LENGTHS):
        action = rng.uniform(-0.05, 0.05, (n, 7)).astype(np.float32)
        action[:, 6] = (np.arange(n) < n // 2).astype(np.float32)
        state = rng.uniform(-0.5, 0.5, (n, 7)).astype(np.float32)
        out.append({"action": action, "state": state, "images": np.stack([_frame(e, t) for t in range(n)]),
                    "task": e % 2})
    return out


def _fixed(values: np.ndarray) -> pa.Array:
    return pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1)), values.shape[1])


def _frame_columns(e: int, ep: dict, start: int, fps: int) -> dict:
    n = len(ep["action"])
    return {"observation.state": _fixed(ep["state"]), "action": _fixed(ep["action"]),
            "timestamp": pa.array(np.arange(n, dtype=np.float32) / fps), "frame_index": pa.array(np.arange(n)),
            "episode_index": pa.array(np.full(n, e)), "index": pa.array(start + np.arange(n)),
            "task_index": pa.array(np.full(n, ep["task"]))}


def _info(version: str, features: dict, fps: int, n_frames: int, **paths) -> dict:
    defaults = {k: {"dtype": d, "shape": [1], "names": None} for k, d in
                (("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"), ("index", "int64"),
                 ("task_index", "int64"))}
    vec = {"dtype": "float32", "shape": [7], "names": None}
    return {"codebase_version": version, "robot_type": "some_arm", "total_episodes": len(THIRD_PARTY_LENGTHS),
            "total_frames": n_frames, "total_tasks": 2, "chunks_size": 1000, "fps": fps,
            "splits": {"train": f"0:{len(THIRD_PARTY_LENGTHS)}"},
            "features": {**features, "observation.state": vec, "action": vec, **defaults}, **paths}


def _write_v3_third_party(root, fps=30):
    """A LeRobot v3.0 dataset as a third party writes it: pyarrow tables, one PyAV mp4 for all episodes."""
    import av

    eps = _third_party_arrays()
    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    (root / "data" / "chunk-000").mkdir(parents=True)
    video = root / "videos" / "observation.images.front" / "chunk-000" / "file-000.mp4"
    video.parent.mkdir(parents=True)
    with av.open(str(video), "w") as container:
        stream = container.add_stream("libx264", rate=fps, options={"crf": "0"})
        stream.height = stream.width = IMG
        stream.pix_fmt = "yuv444p"
        i = 0
        for ep in eps:
            for img in ep["images"]:
                frame = av.VideoFrame.from_ndarray(img, format="rgb24")
                frame.pts, frame.time_base = i, fractions.Fraction(1, fps)
                i += 1
                for packet in stream.encode(frame):
                    container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    start, rows, tables = 0, [], []
    for e, ep in enumerate(eps):
        n = len(ep["action"])
        tables.append(pa.table(_frame_columns(e, ep, start, fps)))
        rows.append({"episode_index": e, "tasks": [TASKS[ep["task"]]], "length": n, "data/chunk_index": 0,
                     "data/file_index": 0, "dataset_from_index": start, "dataset_to_index": start + n,
                     "videos/observation.images.front/chunk_index": 0, "videos/observation.images.front/file_index": 0,
                     "videos/observation.images.front/from_timestamp": start / fps,
                     "videos/observation.images.front/to_timestamp": (start + n) / fps,
                     "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0})
        start += n
    pq.write_table(pa.concat_tables(tables), root / "data" / "chunk-000" / "file-000.parquet")
    pq.write_table(pa.Table.from_pylist(rows), root / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    pq.write_table(pa.table({"task_index": [0, 1], "task": list(TASKS)}), root / "meta" / "tasks.parquet")
    camera = {"dtype": "video", "shape": [IMG, IMG, 3], "names": ["height", "width", "channels"],
              "info": {"video.fps": fps, "video.codec": "h264"}}
    info = _info("v3.0", {"observation.images.front": camera}, fps, start,
                 data_path="data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
                 video_path="videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4")
    (root / "meta" / "info.json").write_text(json.dumps(info))
    return eps


def _write_v21_third_party(root, fps=15):
    """A LeRobot v2.1 dataset, one parquet per episode, frames embedded as PNG {bytes, path} structs."""
    from PIL import Image

    eps = _third_party_arrays(seed=1)
    (root / "meta").mkdir(parents=True)
    (root / "data" / "chunk-000").mkdir(parents=True)
    start = 0
    for e, ep in enumerate(eps):
        blobs = []
        for img in ep["images"]:
            buf = io.BytesIO()
            Image.fromarray(img).save(buf, format="PNG")
            blobs.append({"bytes": buf.getvalue(), "path": None})
        struct = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
        columns = {"observation.images.front": pa.array(blobs, struct), **_frame_columns(e, ep, start, fps)}
        pq.write_table(pa.table(columns), root / "data" / "chunk-000" / f"episode_{e:06d}.parquet")
        start += len(ep["action"])
    lines = [json.dumps({"episode_index": e, "tasks": [TASKS[ep["task"]]], "length": len(ep["action"])})
             for e, ep in enumerate(eps)]
    (root / "meta" / "episodes.jsonl").write_text("\n".join(lines) + "\n")
    (root / "meta" / "tasks.jsonl").write_text("\n".join(json.dumps({"task_index": i, "task": t})
                                                         for i, t in enumerate(TASKS)) + "\n")
    camera = {"dtype": "image", "shape": [IMG, IMG, 3], "names": ["height", "width", "channel"]}
    info = _info("v2.1", {"observation.images.front": camera}, fps, start,
                 data_path="data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
                 video_path="videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4")
    (root / "meta" / "info.json").write_text(json.dumps(info))
    return eps


@pytest.fixture(scope="module")
def v3_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("v3") / "third_party"
    return root, _write_v3_third_party(root)


@pytest.fixture(scope="module")
def v21_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("v21") / "third_party"
    return root, _write_v21_third_party(root)


def _check_third_party(root, eps, tmp_path, name="lerobot_some_arm"):
    cfg = _config(root, tmp_path, name=name, action_bounds="minmax")
    stats = dataset_statistics(cfg)[name]
    assert stats.num_episodes == 3 and stats.num_transitions == sum(THIRD_PARTY_LENGTHS)
    batches = _batches(cfg, stage="pretrain", action_horizon=1)
    n = sum(THIRD_PARTY_LENGTHS) // 4
    assert len(batches) == n  # recorded actions: every frame is a sample, in order
    for b in batches:
        o = b.observation
        assert o.image.shape == (4, 24, 24, 3) and o.state.shape == (4, 7) and b.actions.shape == (4, 1, 7)
        assert o.image_present.all() and o.state_present.all() and not o.point_cloud_present.any()
    got = np.concatenate([unnormalize(b.actions[:, 0], stats.action) for b in batches])
    want = np.concatenate([ep["action"] for ep in eps])[: 4 * n]
    np.testing.assert_allclose(got, want, atol=1e-6)
    first = batches[0].observation
    texts = [TOKENIZER.decode(t[m]) for t, m in zip(first.text_tokens, first.text_mask)]
    assert all(TASKS[0] in t for t in texts)
    # the raw frames: each episode's own, in order
    ds = reader.open_builder(str(root), name)
    episodes = list(reader.numpy_episodes(reader.episode_dataset(ds, "train", keys=std.step_keys(get_spec(name)),
                                                                 seed=0, shuffle=False)))
    assert [e["episode_id"] for e in episodes] == ["episode_000000", "episode_000001", "episode_000002"]
    for raw, ep in zip(episodes, eps):
        np.testing.assert_array_equal(raw["steps"]["action"], ep["action"])
        np.testing.assert_array_equal(raw["steps"]["observation"]["state"], ep["state"])
        assert np.abs(raw["steps"]["observation"]["images.front"].astype(int) - ep["images"]).max() <= 2
        assert raw["steps"]["language_instruction"][0].decode() == TASKS[ep["task"]]
    return episodes


def test_third_party_v3_video(v3_dir, tmp_path):
    root, eps = v3_dir
    _check_third_party(root, eps, tmp_path)


def test_third_party_v21_embedded_images(v21_dir, tmp_path):
    root, eps = v21_dir
    for raw, ep in zip(_check_third_party(root, eps, tmp_path), eps):
        np.testing.assert_array_equal(raw["steps"]["observation"]["images.front"], ep["images"])  # PNG: lossless


def test_lerobot_spec_and_splits(v3_dir):
    spec = lerobot_spec("lerobot_x", image="observation.images.top", wrist="observation.images.wrist", state=None,
                        action="action.eef")
    assert (spec.kind, spec.image_key, spec.wrist_image_key, spec.state_layout, spec.action_keys) == (
        "oxe", "images.top", "images.wrist", "none", ("eef",))
    assert get_spec("lerobot_some_arm").image_key == "images.front"
    with pytest.raises(ValueError, match="must start with"):
        lerobot_spec("lerobot_y", image="images.top")
    import tensorflow_datasets as tfds

    root, _ = v3_dir
    ds = LeRobotDataset(root, "lerobot_some_arm", get_spec("lerobot_some_arm"))
    assert ds.split_indices("train") == [0, 1, 2] and ds.split_indices("train[:67%]") == [0, 1]
    assert ds.split_indices("train[1:]") == [1, 2] and ds.split_indices("train[-1:]") == [2]
    shards = [ds.split_indices(s) for s in tfds.even_splits("train", n=2, drop_remainder=False)]
    assert sorted(sum(shards, [])) == [0, 1, 2] and all(shards)
    with pytest.raises(DataError, match="no split 'val'"):
        ds.split_indices("val")

    def order(seed):  # training reads: seeded shuffle, reshuffled every pass, repeated
        episodes = reader.episode_dataset(ds, "train", keys=["action"], seed=seed, shuffle=True, repeat=True)
        return [int(e["episode_metadata"]["episode_index"]) for e in episodes.take(6).as_numpy_iterator()]

    assert order(3) == order(3)
    assert sorted(order(3)[:3]) == sorted(order(3)[3:]) == [0, 1, 2]


# ---------------------------------------------------------------- (d) errors


def _copy(root, tmp_path):
    out = tmp_path / "copy"
    shutil.copytree(root, out)
    return out


def _raises(match, fn, *args, **kw):
    with pytest.raises(DataError, match=match) as info:
        fn(*args, **kw)
    return info.value


def test_missing_files_and_unknown_version(v3_dir, v21_dir, tmp_path):
    name = "lerobot_some_arm"
    root = _copy(v3_dir[0], tmp_path / "a")
    (root / "videos" / "observation.images.front" / "chunk-000" / "file-000.mp4").unlink()
    e = _raises(r"missing file .*file-000\.mp4", reader.open_builder, str(root), name)
    assert e.episode == "episode_000000" and e.key == "videos/observation.images.front/chunk-000/file-000.mp4"
    root = _copy(v3_dir[0], tmp_path / "b")
    (root / "meta" / "tasks.parquet").unlink()
    assert _raises("missing file", reader.open_builder, str(root), name).key == "meta/tasks.parquet"
    (root / "meta" / "info.json").unlink()
    assert _raises(r"no LeRobot dataset .*meta/info.json missing", reader.open_builder, str(root), name).key == (
        "meta/info.json")
    root = _copy(v21_dir[0], tmp_path / "c")
    (root / "data" / "chunk-000" / "episode_000001.parquet").unlink()
    e = _raises("missing file", reader.open_builder, str(root), name)
    assert e.episode == "episode_000001" and e.key == "data/chunk-000/episode_000001.parquet"
    root = _copy(v3_dir[0], tmp_path / "d")
    info = json.loads((root / "meta" / "info.json").read_text())
    (root / "meta" / "info.json").write_text(json.dumps({**info, "codebase_version": "v1.6"}))
    assert _raises("unknown codebase_version 'v1.6'", reader.open_builder, str(root), name).key == "codebase_version"


def test_lengths_that_disagree(v3_dir, v21_dir, tmp_path):
    name = "lerobot_some_arm"
    root = _copy(v3_dir[0], tmp_path / "a")
    path = root / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
    rows = pq.read_table(path).to_pylist()
    rows[1]["length"] += 2
    rows[1]["dataset_to_index"] += 2
    pq.write_table(pa.Table.from_pylist(rows), path)
    e = _raises(r"lengths disagree: the episodes table gives 11 frames, .*file-000\.parquet holds 9",
                reader.open_builder, str(root), name)
    assert e.episode == "episode_000001" and e.key == "length"
    # v2.1: found when the episode is read, inside tf.data, and re-raised as the DataError it is
    root = _copy(v21_dir[0], tmp_path / "b")
    lines = (root / "meta" / "episodes.jsonl").read_text().splitlines()
    lines[2] = lines[2].replace('"length": 15', '"length": 14')
    (root / "meta" / "episodes.jsonl").write_text("\n".join(lines))
    e = _raises("lengths disagree: the episodes table gives 14 frames", dataset_statistics,
                _config(root, tmp_path, name=name))
    assert e.episode == "episode_000002"


def test_undecodable_video(v3_dir, tmp_path):
    name = "lerobot_some_arm"
    root = _copy(v3_dir[0], tmp_path)
    (root / "videos" / "observation.images.front" / "chunk-000" / "file-000.mp4").write_bytes(b"not a video" * 100)
    e = _raises(r"undecodable video: cannot decode video .*file-000\.mp4", dataset_statistics,
                _config(root, tmp_path, name=name))
    # every episode's frames are in that file; episodes load in parallel, so any of them may be the first to fail
    assert e.episode.startswith("episode_00000") and e.key == "observation.images.front"
    stats = dataset_statistics(_config(v3_dir[0], tmp_path, name=name))  # of the intact copy
    with pytest.raises(DataError, match="undecodable video") as info:
        _batches(_config(root, tmp_path, name=name), stage="pretrain", action_horizon=1, statistics=stats)
    assert info.value.key == "observation.images.front"


def test_missing_feature(v3_dir, rig_pair, tmp_path):
    root = _copy(v3_dir[0], tmp_path)
    info = json.loads((root / "meta" / "info.json").read_text())
    info["features"]["observation.images.top"] = info["features"].pop("observation.images.front")
    (root / "meta" / "info.json").write_text(json.dumps(info))
    e = _raises(r"missing feature 'observation.images.front'", dataset_statistics,
                _config(root, tmp_path, name="lerobot_some_arm"))
    assert e.key == "observation.images.front" and "observation.images.top" in str(e)
    # declared in info.json but not in the data file
    ds = LeRobotDataset(v3_dir[0], "lerobot_some_arm", get_spec("lerobot_some_arm"))
    items = ds.plan(["observation/state"])
    items = (dataclasses.replace(items[0], feature="observation.velocity"),)
    e = _raises("has no column 'observation.velocity'", ds.read_episode, 0, items)
    assert e.episode == "episode_000000" and e.key == "observation.velocity"
    # a wrist-camera model on a rig export recorded without the wrist camera
    eps = [synthetic.episode(FRAMES, image_size=IMG, num_points=PTS, seed=0)]
    plain = write_lerobot_dataset(eps, tmp_path, "mla_rig_plain", image_hw=(IMG, IMG), num_points=PTS, fps=FPS)
    e = _raises("recorded without one", _batches, _config(plain, tmp_path, name="mla_rig_plain"), wrist_image=True)
    assert e.key == "observation.images.wrist"
