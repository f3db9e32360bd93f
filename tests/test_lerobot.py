"""ecosystem/lerobot_format.py: the expert data out as a LeRobot v3 dataset and back in, bit for bit; the schema against
LeRobot's definition of v3 (the literals below are read off huggingface/lerobot's
src/lerobot/datasets/utils.py, not off lerobot_format.py); train.py training from such a folder; tasks.parquet as LeRobot
0.4.4 writes it, the quantiles against numpy, words outside the vocabulary, video features and the codecs' loss."""
import dataclasses
import io
import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from PIL import Image

from ecosystem import lerobot_format
import toy_data
import toy_scene
import train
from toy_env import EnvConfig
from runconfig import RunConfig

# LeRobot's own v3 definitions (utils.py): path templates and the five features every frame has
LEROBOT_DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
LEROBOT_EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
LEROBOT_IMAGE_PATH = "images/{image_key}/episode-{episode_index:06d}/frame-{frame_index:06d}.png"
LEROBOT_DEFAULT_FEATURES = {"timestamp": "float32", "frame_index": "int64", "episode_index": "int64",
                            "index": "int64", "task_index": "int64"}
LEROBOT_INFO_KEYS = {"codebase_version", "robot_type", "total_episodes", "total_frames", "total_tasks", "chunks_size",
                     "data_files_size_in_mb", "video_files_size_in_mb", "fps", "splits", "data_path", "video_path",
                     "features"}
LEROBOT_EPISODE_COLUMNS = {"episode_index", "tasks", "length", "data/chunk_index", "data/file_index",
                           "dataset_from_index", "dataset_to_index", "meta/episodes/chunk_index",
                           "meta/episodes/file_index"}


@pytest.fixture(params=["target", "delta"])
def exported(request, tmp_path):
    cfg = EnvConfig(regime="ambiguous", action=request.param)
    data = toy_data.generate_dataset(cfg, n_demos=5, horizon=8, seed=3, cache_dir=tmp_path / "cache", progress=False)
    return cfg, data, lerobot_format.write_dataset(data, cfg, tmp_path / "ds")


def test_round_trip_gives_the_cache_exactly(exported):
    cfg, data, root = exported
    back = lerobot_format.read_dataset(root, horizon=8, action=cfg.action)
    assert set(back) == set(data)
    for k in data:
        assert back[k].dtype == data[k].dtype and back[k].shape == data[k].shape, k
        assert np.array_equal(back[k], data[k]), k


def test_a_shorter_horizon_chunks_the_same_frames(exported, tmp_path):
    cfg, _, root = exported
    want = toy_data.generate_dataset(cfg, n_demos=5, horizon=3, seed=3, cache_dir=tmp_path / "cache", progress=False)
    back = lerobot_format.read_dataset(root, horizon=3)
    for k in ("actions", "action_is_pad"):
        assert np.array_equal(back[k], want[k]), k


def test_the_schema_is_lerobots_v3(exported):
    cfg, data, root = exported
    info = json.loads((root / "meta/info.json").read_text())
    assert set(info) == LEROBOT_INFO_KEYS and info["codebase_version"] == "v3.0" and info["fps"] == 10
    assert info["data_path"] == LEROBOT_DATA_PATH and info["video_path"] is None
    n_ep, N = len(data["episode_seed"]), len(data["task"])
    assert (info["total_episodes"], info["total_frames"], info["splits"]) == (n_ep, N, {"train": f"0:{n_ep}"})
    feats = info["features"]
    for k, dtype in LEROBOT_DEFAULT_FEATURES.items():
        assert feats[k] == {"dtype": dtype, "shape": [1], "names": None}
    assert feats["observation.image"] == {"dtype": "image", "shape": [32, 32, 3],
                                          "names": ["height", "width", "channels"]}
    assert feats["observation.environment_state"]["shape"] == [cfg.n_objects * toy_scene.OBJECT_DIM]
    assert feats["action"]["names"] == (["target_x", "target_y"] if cfg.action == "target" else ["dx", "dy"])
    frames = pq.read_table(root / LEROBOT_DATA_PATH.format(chunk_index=0, file_index=0)).to_pydict()
    assert set(frames) == set(feats)
    # frame_index counts within an episode, index over the dataset, timestamp = frame_index / fps
    starts = np.searchsorted(data["episode"], np.arange(n_ep))
    frame = np.arange(N) - starts[data["episode"]]
    assert frames["frame_index"] == frame.tolist() and frames["index"] == list(range(N))
    assert np.array_equal(np.float32(frames["timestamp"]), np.float32(frame / 10.0))
    # each frame's image: the PNG in the row and the file at LeRobot's image path, both the pixels
    for i in (0, N - 1):
        cell = frames["observation.image"][i]
        assert cell["path"] == LEROBOT_IMAGE_PATH.format(image_key="observation.image",
                                                         episode_index=data["episode"][i], frame_index=frame[i])
        for src in (io.BytesIO(cell["bytes"]), root / cell["path"]):
            assert np.array_equal(np.asarray(Image.open(src).convert("RGB")), data["pixels"][i])
    # the instruction strings, and each frame's task_index names its episode's words
    tasks = pq.read_table(root / "meta/tasks.parquet").to_pydict()
    assert json.loads(pq.read_schema(root / "meta/tasks.parquet").metadata[b"pandas"])["index_columns"] == ["task"]
    for i in range(N):
        assert tasks["task"][tasks["task_index"].index(frames["task_index"][i])] == \
            toy_scene.detokenize(data["instruction"][i])
    episodes = pq.read_table(root / LEROBOT_EPISODES_PATH.format(chunk_index=0, file_index=0)).to_pydict()
    assert LEROBOT_EPISODE_COLUMNS <= set(episodes)
    assert episodes["length"] == np.bincount(data["episode"]).tolist()
    assert episodes["dataset_from_index"] == starts.tolist()
    # stats: numpy over the cache's own arrays
    stats = json.loads((root / "meta/stats.json").read_text())
    np.testing.assert_allclose(stats["action"]["mean"], data["actions"][:, 0].mean(0), rtol=1e-6)
    np.testing.assert_allclose(stats["observation.state"]["std"], data["agent"].astype(np.float64).std(0), rtol=1e-6)
    np.testing.assert_allclose(np.ravel(stats["observation.image"]["max"]), data["pixels"].max((0, 1, 2)) / 255.0)
    assert np.shape(stats["observation.image"]["mean"]) == (3, 1, 1) and stats["index"]["count"] == [N]


def test_images_are_resized_and_foreign_folders_read(exported):
    cfg, data, root = exported
    back = lerobot_format.read_dataset(root, horizon=8, image_size=16)
    assert back["pixels"].shape == (len(data["task"]), 16, 16, 3)
    # a bilinear reduction keeps each image's mean colour to within a grey level or two
    np.testing.assert_allclose(back["pixels"].mean((1, 2)), data["pixels"].mean((1, 2)), atol=3)
    # a folder without the toy's own columns (as LeRobot's hub datasets are): the world's task unknown
    ep_path = root / LEROBOT_EPISODES_PATH.format(chunk_index=0, file_index=0)
    table = pq.read_table(ep_path)
    pq.write_table(table.select([c for c in table.column_names if not c.startswith("langforce/")]), ep_path)
    back = lerobot_format.read_dataset(root, horizon=8)
    assert (back["task"] == -1).all() and np.array_equal(back["actions"], data["actions"])


def test_bad_folders_are_refused_naming_the_fault(exported, tmp_path):
    cfg, data, root = exported
    with pytest.raises(ValueError, match="meta/info.json"):
        lerobot_format.read_dataset(tmp_path / "nowhere", horizon=8)
    other = "delta" if cfg.action == "target" else "target"
    with pytest.raises(ValueError, match=f"the run's are '{other}'"):
        lerobot_format.read_dataset(root, horizon=8, action=other)
    with pytest.raises(FileExistsError, match="exists"):
        lerobot_format.write_dataset(data, cfg, root)


def test_train_py_trains_from_the_folder_as_from_the_cache(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    torch.set_num_threads(1)
    cfg = RunConfig(mode="baseline", regime="ambiguous", pretrain=False, steps=3, batch_size=8, n_demos=4, eval_episodes=1,
                          cmi_scenes=0)
    lerobot_format.write_dataset(train.load_data(cfg, cfg.n_demos, cfg.seed), cfg.env_config(), "ds")
    a = train.train_policy(cfg, "runs/a")
    b = train.train_policy(dataclasses.replace(cfg, dataset="ds"), "runs/b")
    for (k, p), q in zip(a.state_dict().items(), b.state_dict().values()):
        torch.testing.assert_close(p, q, rtol=0, atol=0, equal_nan=True, msg=k)
    with pytest.raises(ValueError, match="no meta/info.json"):
        dataclasses.replace(cfg, dataset="runs")
    one_goal = EnvConfig(n_goals=1, action="target")  # 5 object rows, where the run's world has 6
    lerobot_format.write_dataset(toy_data.generate_dataset(one_goal, 2, 8, cache_dir="data", progress=False), one_goal, "ds1")
    with pytest.raises(ValueError, match=r"reads 6 object rows of 11, the folder holds \(5, 11\)"):
        train.training_data(dataclasses.replace(cfg, dataset="ds1"))


# LeRobot 0.4.4 writes tasks.parquet with pandas: DataFrame({"task_index": range(n)}, index=tasks).to_parquet(path)
# (datasets/lerobot_dataset.py save_episode_tasks, datasets/utils.py write_tasks). The index is unnamed, so pyarrow
# stores it as the last column, "__index_level_0__", and names it in the pandas metadata; newer releases name the
# index "task". The metadata below is the literal pandas 2 writes for such a frame.
def lerobot_044_tasks(path, tasks: list[str]) -> None:
    pandas_meta = {"index_columns": ["__index_level_0__"], "column_indexes": [
        {"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
         "metadata": {"encoding": "UTF-8"}}], "columns": [
        {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
         "metadata": None},
        {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode", "numpy_type": "object",
         "metadata": None}], "creator": {"library": "pyarrow", "version": "21.0.0"}, "pandas_version": "2.3.3"}
    table = pa.table({"task_index": pa.array(np.arange(len(tasks), dtype=np.int64)),
                      "__index_level_0__": pa.array(tasks, pa.string())})
    pq.write_table(table.replace_schema_metadata({"pandas": json.dumps(pandas_meta)}), path)


def test_tasks_written_as_lerobot_044_writes_them_read_back(exported):
    cfg, data, root = exported
    tasks = pq.read_table(root / "meta/tasks.parquet").to_pydict()
    lerobot_044_tasks(root / "meta/tasks.parquet", tasks["task"])
    assert pq.read_table(root / "meta/tasks.parquet").column_names == ["task_index", "__index_level_0__"]
    back = lerobot_format.read_dataset(root, horizon=8)
    assert np.array_equal(back["instruction"], data["instruction"]) and np.array_equal(back["actions"], data["actions"])
    pq.write_table(pa.table({"task_index": pa.array([0]), "words": pa.array(["push"])}), root / "meta/tasks.parquet")
    with pytest.raises(ValueError, match=r"no task strings beside task_index \(columns \['task_index', 'words'\]"):
        lerobot_format.read_dataset(root, horizon=8)


def test_stats_carry_lerobots_quantiles_as_numpy_computes_them(exported):
    cfg, data, root = exported
    stats = json.loads((root / "meta/stats.json").read_text())
    arrays = {"action": data["actions"][:, 0], "observation.state": data["agent"],
              "observation.environment_state": data["objects"].reshape(len(data["agent"]), -1)}
    for key, x in arrays.items():
        assert {"q01", "q10", "q50", "q90", "q99"} <= set(stats[key])  # LeRobot's DEFAULT_QUANTILES' keys
        for q in (1, 10, 50, 90, 99):
            np.testing.assert_allclose(stats[key][f"q{q:02d}"], np.quantile(x.astype(np.float64), q / 100, axis=0),
                                       rtol=1e-12, atol=0, err_msg=f"{key} q{q:02d}")
    # images: per channel over every pixel, in [0, 1], shaped (3, 1, 1) as LeRobot's validator requires
    px = data["pixels"].reshape(-1, 3) / 255.0
    assert np.shape(stats["observation.image"]["q50"]) == (3, 1, 1)
    np.testing.assert_allclose(np.ravel(stats["observation.image"]["q99"]), np.quantile(px, 0.99, axis=0), rtol=1e-12)
    assert stats["observation.image"]["count"] == [len(data["pixels"])]


def test_words_outside_the_vocabulary_are_refused_naming_them(exported):
    cfg, data, root = exported
    tasks = pq.read_table(root / "meta/tasks.parquet")
    strings = ["put the bowl on the plate"] + tasks.column("task").to_pylist()[1:]
    pq.write_table(tasks.set_column(0, "task", pa.array(strings)), root / "meta/tasks.parquet")
    with pytest.raises(ValueError, match=r"'put the bowl on the plate' has words outside the vocabulary, \['put', "
                                         r"'bowl', 'on', 'plate'\]; the vocabulary is \['block', 'to', 'goal'"):
        lerobot_format.read_dataset(root, horizon=8)


# LeRobot's video feature (datasets/utils.py DEFAULT_VIDEO_PATH, video_utils.get_video_info, lerobot_dataset.py
# _save_episode_video): one mp4 per key holds episode after episode; each episode's row says where.
LEROBOT_VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
LEROBOT_VIDEO_INFO = {"video.height", "video.width", "video.codec", "video.pix_fmt", "video.is_depth_map", "video.fps",
                      "video.channels", "has_audio"}
LEROBOT_VIDEO_COLUMNS = {"videos/observation.image/" + c for c in ("chunk_index", "file_index", "from_timestamp",
                                                                    "to_timestamp")}


def test_video_features_follow_lerobots_layout_and_lossless_reads_back_exactly(tmp_path):
    pytest.importorskip("av", reason=lerobot_format.VIDEO_INSTALL)
    cfg = EnvConfig(regime="ambiguous", action="target")
    data = toy_data.generate_dataset(cfg, n_demos=3, horizon=8, seed=3, cache_dir=tmp_path / "cache", progress=False)
    root = lerobot_format.write_dataset(data, cfg, tmp_path / "ds", video="lossless")
    info = json.loads((root / "meta/info.json").read_text())
    assert info["video_path"] == LEROBOT_VIDEO_PATH
    feat = info["features"]["observation.image"]
    assert feat["dtype"] == "video" and feat["shape"] == [32, 32, 3] and set(feat["info"]) == LEROBOT_VIDEO_INFO
    assert (feat["info"]["video.fps"], feat["info"]["video.height"], feat["info"]["has_audio"]) == (10, 32, False)
    frames = pq.read_table(root / LEROBOT_DATA_PATH.format(chunk_index=0, file_index=0))
    assert "observation.image" not in frames.column_names and not (root / "images").exists()
    episodes = pq.read_table(root / LEROBOT_EPISODES_PATH.format(chunk_index=0, file_index=0)).to_pydict()
    assert LEROBOT_VIDEO_COLUMNS <= set(episodes)
    lengths = np.bincount(data["episode"])
    assert np.allclose(episodes["videos/observation.image/from_timestamp"], np.r_[0, np.cumsum(lengths)[:-1]] / 10)
    assert np.allclose(episodes["videos/observation.image/to_timestamp"], np.cumsum(lengths) / 10)
    mp4, times = lerobot_format.read_mp4(root / LEROBOT_VIDEO_PATH.format(video_key="observation.image", chunk_index=0,
                                                                    file_index=0))
    assert np.allclose(times, np.arange(len(data["pixels"])) / 10)
    back = lerobot_format.read_dataset(root, horizon=8)
    for k in data:
        assert np.array_equal(back[k], data[k]), k


@pytest.mark.parametrize("codec", ["h264", "av1"])
def test_lossy_codecs_stay_within_their_measured_loss(tmp_path, codec):
    """yuv420p halves the colour planes: on 32-pixel frames the edges of small objects lose most (docs/lerobot.md
    measures max 123 and 110, mean 4.2 and 3.6 grey levels); the bound is the measured mean with a margin."""
    pytest.importorskip("av", reason=lerobot_format.VIDEO_INSTALL)
    cfg = EnvConfig(regime="ambiguous", action="target")
    data = toy_data.generate_dataset(cfg, n_demos=3, horizon=8, seed=3, cache_dir=tmp_path / "cache", progress=False)
    back = lerobot_format.read_dataset(lerobot_format.write_dataset(data, cfg, tmp_path / "ds", video=codec), horizon=8)
    err = np.abs(back["pixels"].astype(int) - data["pixels"])
    assert back["pixels"].shape == data["pixels"].shape and 0 < err.mean() < 6
    assert np.array_equal(back["actions"], data["actions"])


def test_video_needs_pyav_and_says_how_to_install_it(monkeypatch, tmp_path):
    import builtins
    real = builtins.__import__
    monkeypatch.setattr(builtins, "__import__", lambda name, *a, **k: (_ for _ in ()).throw(ImportError(name))
                        if name == "av" else real(name, *a, **k))
    assert not lerobot_format.video_available()
    with pytest.raises(ImportError, match="pip install -r requirements-video.txt"):
        lerobot_format.write_mp4(np.zeros((2, 4, 4, 3), np.uint8), tmp_path / "x.mp4", 10)
    with pytest.raises(ValueError, match="even height and width"):
        lerobot_format.write_mp4(np.zeros((2, 5, 4, 3), np.uint8), tmp_path / "x.mp4", 10)
    with pytest.raises(ValueError, match="video='vp9'"):
        lerobot_format.write_dataset({}, EnvConfig(), tmp_path / "ds", video="vp9")
