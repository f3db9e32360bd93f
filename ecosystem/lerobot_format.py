"""The LeRobot v3 dataset format, both ways: the expert data out as a LeRobot dataset, a LeRobot
dataset in as the arrays the trainer reads.

A v3 dataset is a folder (checked field by field against huggingface/lerobot's own definition,
src/lerobot/datasets/utils.py at commit 00536c6c5befae023797ca46b5719785043a5695: its path templates,
DEFAULT_FEATURES and create_empty_dataset_info; docs/lerobot.md lists every field and where ours differs):

    meta/info.json                              codebase_version "v3.0", fps, totals, path templates, features
    meta/stats.json                             per feature: min, max, mean, std, count, q01 q10 q50 q90 q99
    meta/tasks.parquet                          the instruction strings (the index) and their task_index
    meta/episodes/chunk-000/file-000.parquet    one row per episode: its length, tasks, where its rows lie
    data/chunk-000/file-000.parquet             one row per frame, every episode in one file
    images/observation.image/episode-NNNNNN/frame-NNNNNN.png
    videos/observation.image/chunk-000/file-000.mp4   instead of the PNGs, with write_dataset(video=...)

A frame (one row) is what the env showed and what the expert did then: `action` (2,) float32,
`observation.state` (the agent's position), `observation.environment_state` (the object rows, flattened
to n_objects * OBJECT_DIM), `observation.image` (a PNG, in the row as HF datasets' Image struct {bytes,
path} and beside it as a file), `timestamp` = frame_index / fps, `frame_index`, `episode_index`, `index`
(over the whole dataset) and `task_index`. The action's `names` say its semantics: ("target_x",
"target_y") for absolute targets, ("dx", "dy") for steps. What LeRobot has no field for and the toy's
cache holds (the world's task index, the cue's task, each episode's seed) are extra columns of the
episodes table, `langforce/...`; a dataset without them (LIBERO's) reads as task -1.

Video (optional, PyAV: `pip install -r requirements-video.txt`; LeRobot decodes and writes with it too):
`write_mp4` / `read_mp4` encode and decode frames with one of CODECS; "lossless" (RGB H.264 at qp 0)
reads back frame-exact, "h264" (yuv420p) is what LeRobot's evaluation writes its eval_episode_{n}.mp4
with, "av1" LeRobot's dataset default. A video feature stores every episode in one file, episode after
episode, its place in the episodes table's videos/<key>/from_timestamp and to_timestamp.

Reading (`read_dataset`) makes what toy_data.generate_dataset returns: per-frame actions chunked at load
time into (N, T, 2) with `action_is_pad`, padded past an episode's end with "stand still" (a zero step,
or the last target again: LeRobot's own padding repeats the last frame, the same for targets), the task
string tokenised (words outside toy_scene.VOCAB refused naming them and the vocabulary), both namings of
tasks.parquet's string column read (LeRobot 0.4.4 leaves the pandas index unnamed, `__index_level_0__`;
newer writers name it `task`), video features decoded, the images resized to the side asked for. This file
imports only toy_env, numpy, pyarrow and PIL (and av inside the video functions).
"""
import io
import json
from fractions import Fraction
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

import toy_env
import toy_scene

CODEBASE_VERSION = "v3.0"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
IMAGE_PATH = "images/{image_key}/episode-{episode_index:06d}/frame-{frame_index:06d}.png"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)  # LeRobot's DEFAULT_QUANTILES, stored as q01 ... q99
# codec, pixel format, encoder options of each video setting (measured losses: docs/lerobot.md)
CODECS = {"lossless": ("libx264rgb", "rgb24", {"qp": "0"}),          # RGB H.264, no quantisation: frame-exact
          "h264": ("libx264", "yuv420p", {}),                        # LeRobot's eval videos (io_utils.write_video)
          "av1": ("libsvtav1", "yuv420p", {"crf": "30", "g": "2"})}  # LeRobot's datasets (encode_video_frames)
VIDEO_INSTALL = "pip install -r requirements-video.txt"
IMAGE_KEY = "observation.image"
ACTION_NAMES = {"target": ["target_x", "target_y"], "delta": ["dx", "dy"]}
DEFAULT_FEATURES = {k: {"dtype": d, "shape": [1], "names": None} for k, d in (
    ("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"), ("index", "int64"),
    ("task_index", "int64"))}
EXTRA = ("episode_seed", "task", "cue_task")  # the cache's keys LeRobot has no field for: langforce/<key>


def features(cfg: "toy_env.EnvConfig", video: str | None = None) -> dict:
    """info.json's features of the toy's frames (shapes as lists, as JSON holds them); with `video` (one of
    CODECS) the image is a video feature, its "info" as LeRobot's get_video_info reads it off the file."""
    n = cfg.n_objects * toy_scene.OBJECT_DIM
    return {"action": {"dtype": "float32", "shape": [toy_env.ACTION_DIM], "names": ACTION_NAMES[cfg.action]},
            "observation.state": {"dtype": "float32", "shape": [toy_env.AGENT_DIM], "names": ["agent_x", "agent_y"]},
            "observation.environment_state": {"dtype": "float32", "shape": [n],
                                              "names": [f"object{i}_{c}" for i in range(cfg.n_objects)
                                                        for c in (*toy_scene.OBJECT_KINDS, "x", "y", "cos4", "sin4",
                                                                  "r", "g", "b")]},
            IMAGE_KEY: {"dtype": "video" if video else "image", "shape": [cfg.image_size, cfg.image_size, 3],
                        "names": ["height", "width", "channels"]},
            **DEFAULT_FEATURES}


def _stats(x: np.ndarray, image: bool = False) -> dict:
    """LeRobot's per-feature statistics: over frames (and, for images, pixels, in [0, 1], shaped (3, 1, 1)).
    NOTE: the quantiles are numpy's exact ones over the whole dataset; LeRobot 0.4.4 estimates each
    episode's from a 5000-bin histogram and pools episodes by the count-weighted mean of their
    quantiles (aggregate_feature_stats), which is not the dataset's quantile. The std is numpy's in
    float64; LeRobot 0.4.4's own writer takes E[x^2] - E[x]^2 in the frames' dtype, so its image
    std (uint8 squares wrap) is wrong, and a constant float32 column gets up to 4e-4
    (docs/lerobot.md)."""
    n, x = len(x), x.astype(np.float64)
    if image:  # (N, H, W, 3): every pixel of every frame, per channel
        x, keep = (x / 255.0).reshape(-1, 3), lambda v: v.reshape(3, 1, 1).tolist()
    else:
        x, keep = x.reshape(n, -1), lambda v: v.tolist()
    out = {"min": keep(x.min(0)), "max": keep(x.max(0)), "mean": keep(x.mean(0)), "std": keep(x.std(0)),
           "count": [n]}
    return out | {f"q{round(q * 100):02d}": keep(np.quantile(x, q, axis=0)) for q in QUANTILES}


def dataset_stats(data: dict) -> dict:
    """meta/stats.json's entries of the features a policy reads, from toy_data.generate_dataset's dict."""
    return {"action": _stats(data["actions"][:, 0]), "observation.state": _stats(data["agent"]),
            "observation.environment_state": _stats(data["objects"]), IMAGE_KEY: _stats(data["pixels"], image=True)}


def _fixed(x: np.ndarray, dtype) -> pa.Array:
    """(N, k) as a fixed-size list column (HF datasets' Sequence(length=k))."""
    x = np.ascontiguousarray(x).reshape(len(x), -1)
    return pa.FixedSizeListArray.from_arrays(pa.array(x.reshape(-1), dtype), x.shape[1])


def _png(img: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    return buf.getvalue()


def _av():
    try:
        import av
    except ImportError as e:
        raise ImportError(f"video needs PyAV, which is optional: {VIDEO_INSTALL}") from e
    return av


def video_available() -> bool:
    """Whether PyAV is installed (write_mp4 and video features need it)."""
    try:
        _av()
    except ImportError:
        return False
    return True


def write_mp4(frames, path, fps: int, codec: str = "h264") -> Path:
    """(N, H, W, 3) uint8 frames as an mp4 at `fps` (frame i at i / fps), encoded with CODECS[codec]."""
    if codec not in CODECS:
        raise ValueError(f"codec={codec!r}, expected one of {sorted(CODECS)}")
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8 or not len(frames):
        raise ValueError(f"frames must be (N, H, W, 3) uint8 with N >= 1, got {frames.shape} {frames.dtype}")
    N, H, W, _ = frames.shape
    if H % 2 or W % 2:  # yuv420p halves the chroma planes
        raise ValueError(f"frames of {H} x {W}: video needs an even height and width")
    av, (name, pix_fmt, options) = _av(), CODECS[codec]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), mode="w") as container:
        stream = container.add_stream(name, rate=fps)
        stream.width, stream.height, stream.pix_fmt, stream.options = W, H, pix_fmt, dict(options)
        for i, img in enumerate(frames):
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
            frame.pts, frame.time_base = i, Fraction(1, fps)
            container.mux(stream.encode(frame))
        container.mux(stream.encode())
    return path


def read_mp4(path) -> tuple[np.ndarray, np.ndarray]:
    """(frames (N, H, W, 3) uint8, their timestamps in seconds (N,)) of an mp4's first video stream."""
    with _av().open(str(path)) as container:
        frames = [(f.time, f.to_ndarray(format="rgb24")) for f in container.decode(video=0)]
    return np.stack([f for _, f in frames]), np.array([t for t, _ in frames], np.float64)


def video_info(path) -> dict:
    """A video feature's "info" as LeRobot's get_video_info writes it (video.* and has_audio)."""
    with _av().open(str(path)) as container:
        s = container.streams.video[0]
        # NOTE: channels 3 for every CODECS format; LeRobot's own guess knows no "gbrp" (the lossless one)
        return {"video.height": s.height, "video.width": s.width, "video.codec": s.codec.canonical_name,
                "video.pix_fmt": s.pix_fmt, "video.is_depth_map": False, "video.fps": int(s.base_rate),
                "video.channels": 3, "has_audio": bool(container.streams.audio)}


def write_dataset(data: dict, cfg: "toy_env.EnvConfig", root, fps: int | None = None, video: str | None = None) -> Path:
    """The expert data (toy_data.generate_dataset's dict, made with `cfg`) as a LeRobot v3 dataset in `root`,
    which must not exist yet (a dataset is written whole, never merged into). `video` (one of CODECS) stores
    the frames as one mp4 (a video feature) instead of PNGs."""
    root, fps = Path(root), fps or cfg.control_hz
    if root.exists():
        raise FileExistsError(f"{root} exists: a dataset is written into a new folder")
    if video is not None and video not in CODECS:
        raise ValueError(f"video={video!r}, expected None or one of {sorted(CODECS)}")
    ep, N = data["episode"], len(data["episode"])
    if not np.array_equal(np.unique(ep), np.arange(len(data["episode_seed"]))) or np.any(np.diff(ep) < 0):
        raise ValueError(f"episode indices must run 0..{len(data['episode_seed']) - 1} in order, got {np.unique(ep)}")
    starts = np.searchsorted(ep, np.arange(ep.max() + 1))
    frame = np.arange(N) - starts[ep]
    texts = [toy_scene.detokenize(i) for i in data["instruction"][starts]]   # one instruction per episode
    tasks = list(dict.fromkeys(texts))                                    # in order of first appearance
    task_index = np.array([tasks.index(t) for t in texts], np.int64)[ep]
    lengths = np.diff(np.append(starts, N))
    videos = {}
    if video:  # every episode in one file, one after the other: episode e's frames from starts[e] / fps on
        mp4 = write_mp4(data["pixels"], root / VIDEO_PATH.format(video_key=IMAGE_KEY, chunk_index=0, file_index=0),
                        fps, video)
        videos = {f"videos/{IMAGE_KEY}/chunk_index": np.zeros(len(starts), np.int64),
                  f"videos/{IMAGE_KEY}/file_index": np.zeros(len(starts), np.int64),
                  f"videos/{IMAGE_KEY}/from_timestamp": starts / fps,
                  f"videos/{IMAGE_KEY}/to_timestamp": (starts + lengths) / fps}
    else:
        paths = [IMAGE_PATH.format(image_key=IMAGE_KEY, episode_index=int(e), frame_index=int(f))
                 for e, f in zip(ep, frame)]
        pngs = [_png(img) for img in data["pixels"]]
        for rel, png in zip(paths, pngs):
            (root / rel).parent.mkdir(parents=True, exist_ok=True)
            (root / rel).write_bytes(png)
    columns = {
        "action": _fixed(data["actions"][:, 0], pa.float32()),  # the action executed at this frame
        "observation.state": _fixed(data["agent"], pa.float32()),
        "observation.environment_state": _fixed(data["objects"], pa.float32()),
        **({} if video else {IMAGE_KEY: pa.StructArray.from_arrays(
            [pa.array(pngs, pa.binary()), pa.array(paths, pa.string())], names=["bytes", "path"])}),
        "timestamp": pa.array((frame / fps).astype(np.float32)), "frame_index": pa.array(frame.astype(np.int64)),
        "episode_index": pa.array(ep), "index": pa.array(np.arange(N, dtype=np.int64)),
        "task_index": pa.array(task_index)}
    _write(pa.table(columns), root / DATA_PATH.format(chunk_index=0, file_index=0))
    episodes = {"episode_index": np.arange(len(starts), dtype=np.int64), "tasks": [[t] for t in texts],
                "length": lengths.astype(np.int64), "data/chunk_index": np.zeros(len(starts), np.int64),
                "data/file_index": np.zeros(len(starts), np.int64), "dataset_from_index": starts.astype(np.int64),
                "dataset_to_index": (starts + lengths).astype(np.int64),
                "meta/episodes/chunk_index": np.zeros(len(starts), np.int64),
                "meta/episodes/file_index": np.zeros(len(starts), np.int64), **videos,
                **{f"langforce/{k}": (data[k] if k == "episode_seed" else data[k][starts]).astype(np.int64)
                   for k in EXTRA}}
    _write(pa.table({k: pa.array(v) for k, v in episodes.items()}),
           root / EPISODES_PATH.format(chunk_index=0, file_index=0))
    # the strings are the index of the DataFrame LeRobot reads (pandas metadata), task_index its one column
    pandas_meta = {"index_columns": ["task"], "column_indexes": [], "columns": [
        {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None},
        {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
         "metadata": None}]}
    _write(pa.table({"task": pa.array(tasks, pa.string()), "task_index": pa.array(np.arange(len(tasks)))})
           .replace_schema_metadata({"pandas": json.dumps(pandas_meta)}), root / "meta/tasks.parquet")
    feats = features(cfg, video)
    if video:
        feats[IMAGE_KEY]["info"] = video_info(mp4)
    stats = {**dataset_stats(data), **{k: _stats(columns[k].to_numpy()) for k in DEFAULT_FEATURES}}
    info = {"codebase_version": CODEBASE_VERSION, "robot_type": "langforce_push_2d", "total_episodes": len(starts),
            "total_frames": N, "total_tasks": len(tasks), "chunks_size": 1000, "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 200, "fps": fps, "splits": {"train": f"0:{len(starts)}"},
            "data_path": DATA_PATH, "video_path": VIDEO_PATH if video else None, "features": feats}
    (root / "meta/info.json").write_text(json.dumps(info, indent=4))
    (root / "meta/stats.json").write_text(json.dumps(stats, indent=4))
    return root


def _write(table: pa.Table, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path)


def _column(table: pa.Table, key: str, dtype) -> np.ndarray:
    """A column as (N, k) (list columns) or (N,) numpy."""
    col = table.column(key).combine_chunks()
    if pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type):
        return col.flatten().to_numpy(zero_copy_only=False).astype(dtype).reshape(len(col), -1)
    return col.to_numpy(zero_copy_only=False).astype(dtype)


def _image(cell: dict, root: Path, size: int | None) -> np.ndarray:
    return _resized(Image.open(io.BytesIO(cell["bytes"]) if cell.get("bytes") else root / cell["path"]), size)


def _resized(img: Image.Image, size: int | None) -> np.ndarray:
    img = img.convert("RGB")
    if size and img.size != (size, size):  # e.g. LIBERO's 256 x 256 frames for a backbone that wants 32
        img = img.resize((size, size), Image.BILINEAR)
    return np.asarray(img, np.uint8)


def _tasks(root: Path) -> dict:
    """meta/tasks.parquet as {task_index: string}. The strings are the pandas index of the DataFrame LeRobot
    wrote: unnamed, as column `__index_level_0__`, from LeRobot 0.4.4; named `task` by newer writers."""
    table = pq.read_table(root / "meta/tasks.parquet")
    index = json.loads((table.schema.metadata or {}).get(b"pandas", b"{}")).get("index_columns", [])
    names = [c for c in (*index, "task", "__index_level_0__") if isinstance(c, str) and c in table.column_names]
    if not names or "task_index" not in table.column_names:
        raise ValueError(f"{root}/meta/tasks.parquet: no task strings beside task_index (columns "
                         f"{table.column_names}, pandas index {index})")
    return dict(zip(table.column("task_index").to_pylist(), table.column(names[0]).to_pylist()))


def encode_task(text: str, where: str = "") -> np.ndarray:
    """A task string as the policy's token ids (toy_scene.encode_instruction); a word outside toy_scene.VOCAB is
    refused naming it and the vocabulary (docs/lerobot.md says what to change to train on another)."""
    unknown = [w for w in text.lower().split() if w not in toy_scene.VOCAB[1:]]
    if unknown:
        raise ValueError(f"{where}the task {text!r} has words outside the vocabulary, {unknown}; the vocabulary is "
                         f"{toy_scene.VOCAB[1:]} (docs/lerobot.md: training on another vocabulary)")
    return toy_scene.encode_instruction(text)


def _video_frames(root: Path, info: dict, key: str, episodes: dict, ep: np.ndarray, frame: np.ndarray,
                  size: int | None) -> np.ndarray:
    """Each row's frame of video feature `key`: episode e's frame f at from_timestamp + f / fps of its file."""
    fps, col, files, out = info["fps"], f"videos/{key}/", {}, []
    row = {int(e): i for i, e in enumerate(episodes["episode_index"])}
    for index, f in zip(ep, frame):
        e = row[int(index)]
        where = (episodes[col + "chunk_index"][e], episodes[col + "file_index"][e])
        if where not in files:
            imgs, times = read_mp4(root / info["video_path"].format(video_key=key, chunk_index=where[0],
                                                                    file_index=where[1]))
            files[where] = (imgs, {int(round(t * fps)): i for i, t in enumerate(times)})
        imgs, at = files[where]
        k = int(round((episodes[col + "from_timestamp"][e] + f / fps) * fps))
        if k not in at:
            raise ValueError(f"{root}: {key} has no frame at {k / fps:.3f} s of its file {where} (episode {e}, "
                             f"frame {f})")
        out.append(imgs[at[k]])
    return np.stack([_resized(Image.fromarray(img), size) for img in out])


def read_dataset(root, horizon: int, image_size: int | None = None, image_key: str | None = None,
                 action: str | None = None) -> dict:
    """A LeRobot v3 folder as toy_data.generate_dataset's dict (every key, the same dtypes): the per-frame
    actions chunked to `horizon` with action_is_pad, the task strings tokenised (toy_scene.VOCAB: a word
    outside it raises naming it), the frames of `image_key` (default: the first image feature) resized to
    `image_size` (None: as stored). With `action` (toy_env.ACTIONS), a folder whose action names say the
    other semantics is refused. Video features are decoded with PyAV (optional: VIDEO_INSTALL)."""
    root = Path(root)
    try:
        info = json.loads((root / "meta/info.json").read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"{root} is not a LeRobot dataset: meta/info.json cannot be read ({e})") from e
    if not str(info.get("codebase_version", "")).startswith("v3"):
        raise ValueError(f"{root}: codebase_version {info.get('codebase_version')!r}, this reader reads v3.x")
    feats = info["features"]
    images = [k for k, f in feats.items() if f["dtype"] in ("image", "video")]
    if image_key is None and not images:
        raise ValueError(f"{root} has no image or video feature ({sorted(feats)})")
    image_key = image_key or images[0]
    if image_key not in images:
        raise ValueError(f"{root}: feature {image_key!r} is not an image or video feature ({sorted(feats)})")
    files = sorted((root / "data").glob("*/*.parquet"))
    if not files:
        raise ValueError(f"{root}: no parquet file under data/")
    table = pa.concat_tables([pq.read_table(f) for f in files]).sort_by("index")
    text = _tasks(root)
    ep = _column(table, "episode_index", np.int64)
    N, state = len(ep), _column(table, "observation.state", np.float32)
    actions = _column(table, "action", np.float32)
    starts = np.flatnonzero(np.r_[True, ep[1:] != ep[:-1]])
    ends = np.append(starts[1:], N)
    # chunks: row i holds the actions of frames i .. i + T - 1 of its episode, past its end "stand still"
    names = feats["action"].get("names")
    if action is not None and names in ACTION_NAMES.values() and names != ACTION_NAMES[action]:
        raise ValueError(f"{root}: its actions are {names}, the run's are {action!r} {ACTION_NAMES[action]}")
    still_is_zero = names == ACTION_NAMES["delta"]
    seg = np.repeat(np.arange(len(starts)), ends - starts)
    idx = np.arange(N)[:, None] + np.arange(horizon)                                   # (N, T)
    pad = idx >= ends[seg][:, None]
    chunks = actions[np.minimum(idx, ends[seg][:, None] - 1)]
    if still_is_zero:
        chunks[pad] = 0.0
    task_ids = _column(table, "task_index", np.int64)
    ids = {t: encode_task(text[t], f"{root}: ") for t in np.unique(task_ids).tolist()}
    ep_files = sorted((root / "meta/episodes").glob("*/*.parquet"))
    episodes = {} if not ep_files else \
        pa.concat_tables([pq.read_table(f) for f in ep_files]).sort_by("episode_index").to_pydict()
    if feats[image_key]["dtype"] == "video":
        frame = _column(table, "frame_index", np.int64)
        pixels = _video_frames(root, info, image_key, episodes, ep, frame, image_size)
    else:
        pixels = np.stack([_image(c, root, image_size) for c in table.column(image_key).to_pylist()])
    out = {"pixels": pixels, "agent": state, "instruction": np.stack([ids[int(t)] for t in task_ids]),
           "episode": seg.astype(np.int64), "actions": chunks, "action_is_pad": pad}
    if "observation.environment_state" in feats:
        out["objects"] = _column(table, "observation.environment_state", np.float32).reshape(N, -1, toy_scene.OBJECT_DIM)
    for k in EXTRA:  # the toy's own columns; a dataset made elsewhere has none
        v = np.asarray(episodes.get(f"langforce/{k}", [-1] * len(starts)), np.int64)
        out[k] = v if k == "episode_seed" else v[seg]
    return out
