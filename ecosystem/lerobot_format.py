"""lerobot.py: the LeRobot v3 dataset format, both ways: the expert data out as a LeRobot dataset, a LeRobot
dataset in as the arrays the trainer reads.

A v3 dataset is a folder (checked field by field against huggingface/lerobot's own definition,
src/lerobot/datasets/utils.py at commit 00536c6c5befae023797ca46b5719785043a5695: its path templates,
DEFAULT_FEATURES and create_empty_dataset_info; docs/lerobot.md lists every field and where ours differs):

    meta/info.json                              codebase_version "v3.0", fps, totals, path templates, features
    meta/stats.json                             per feature: min, max, mean, std, count
    meta/tasks.parquet                          the instruction strings (the index) and their task_index
    meta/episodes/chunk-000/file-000.parquet    one row per episode: its length, tasks, where its rows lie
    data/chunk-000/file-000.parquet             one row per frame, every episode in one file
    images/observation.image/episode-NNNNNN/frame-NNNNNN.png

A frame (one row) is what the env showed and what the expert did then: `action` (2,) float32,
`observation.state` (the agent's position), `observation.environment_state` (the object rows, flattened
to n_objects * OBJECT_DIM), `observation.image` (a PNG, in the row as HF datasets' Image struct {bytes,
path} and beside it as a file), `timestamp` = frame_index / fps, `frame_index`, `episode_index`, `index`
(over the whole dataset) and `task_index`. The action's `names` say its semantics: ("target_x",
"target_y") for absolute targets, ("dx", "dy") for steps. What LeRobot has no field for and the toy's
cache holds (the world's task index, the cue's task, each episode's seed) are extra columns of the
episodes table, `langforce/...`; a dataset without them (LIBERO's) reads as task -1.

Reading (`read_dataset`) makes what toy_data.generate_dataset returns: per-frame actions chunked at load
time into (N, T, 2) with `action_is_pad`, padded past an episode's end with "stand still" (a zero step,
or the last target again: LeRobot's own padding repeats the last frame, the same for targets), the task
string tokenised, the images resized to the side asked for. This file imports only toy_env, numpy,
pyarrow and PIL.
"""
import io
import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

import toy_env

CODEBASE_VERSION = "v3.0"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
IMAGE_PATH = "images/{image_key}/episode-{episode_index:06d}/frame-{frame_index:06d}.png"
IMAGE_KEY = "observation.image"
ACTION_NAMES = {"target": ["target_x", "target_y"], "delta": ["dx", "dy"]}
DEFAULT_FEATURES = {k: {"dtype": d, "shape": [1], "names": None} for k, d in (
    ("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"), ("index", "int64"),
    ("task_index", "int64"))}
EXTRA = ("episode_seed", "task", "cue_task")  # the cache's keys LeRobot has no field for: langforce/<key>


def features(cfg: "toy_env.EnvConfig") -> dict:
    """info.json's features of the toy's frames (shapes as lists, as JSON holds them)."""
    n = cfg.n_objects * toy_env.OBJECT_DIM
    return {"action": {"dtype": "float32", "shape": [toy_env.ACTION_DIM], "names": ACTION_NAMES[cfg.action]},
            "observation.state": {"dtype": "float32", "shape": [toy_env.AGENT_DIM], "names": ["agent_x", "agent_y"]},
            "observation.environment_state": {"dtype": "float32", "shape": [n],
                                              "names": [f"object{i}_{c}" for i in range(cfg.n_objects)
                                                        for c in (*toy_env.OBJECT_KINDS, "x", "y", "cos4", "sin4",
                                                                  "r", "g", "b")]},
            IMAGE_KEY: {"dtype": "image", "shape": [cfg.image_size, cfg.image_size, 3],
                        "names": ["height", "width", "channels"]},
            **DEFAULT_FEATURES}


def _stats(x: np.ndarray, image: bool = False) -> dict:
    """LeRobot's per-feature statistics: over frames (and, for images, pixels, in [0, 1], shaped (3, 1, 1))."""
    x = x.astype(np.float64)
    if image:
        x, axes, keep = x / 255.0, (0, 1, 2), lambda v: v.reshape(3, 1, 1)
    else:
        x, axes, keep = x.reshape(len(x), -1), 0, lambda v: v
    return {"min": keep(x.min(axes)).tolist(), "max": keep(x.max(axes)).tolist(),
            "mean": keep(x.mean(axes)).tolist(), "std": keep(x.std(axes)).tolist(), "count": [len(x)]}


def _fixed(x: np.ndarray, dtype) -> pa.Array:
    """(N, k) as a fixed-size list column (HF datasets' Sequence(length=k))."""
    x = np.ascontiguousarray(x).reshape(len(x), -1)
    return pa.FixedSizeListArray.from_arrays(pa.array(x.reshape(-1), dtype), x.shape[1])


def _png(img: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    return buf.getvalue()


def write_dataset(data: dict, cfg: "toy_env.EnvConfig", root, fps: int | None = None) -> Path:
    """The expert data (toy_data.generate_dataset's dict, made with `cfg`) as a LeRobot v3 dataset in `root`,
    which must not exist yet (a dataset is written whole, never merged into)."""
    root, fps = Path(root), fps or cfg.control_hz
    if root.exists():
        raise FileExistsError(f"{root} exists: a dataset is written into a new folder")
    ep, N = data["episode"], len(data["episode"])
    if not np.array_equal(np.unique(ep), np.arange(len(data["episode_seed"]))) or np.any(np.diff(ep) < 0):
        raise ValueError(f"episode indices must run 0..{len(data['episode_seed']) - 1} in order, got {np.unique(ep)}")
    starts = np.searchsorted(ep, np.arange(ep.max() + 1))
    frame = np.arange(N) - starts[ep]
    texts = [toy_env.detokenize(i) for i in data["instruction"][starts]]   # one instruction per episode
    tasks = list(dict.fromkeys(texts))                                    # in order of first appearance
    task_index = np.array([tasks.index(t) for t in texts], np.int64)[ep]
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
        IMAGE_KEY: pa.StructArray.from_arrays([pa.array(pngs, pa.binary()), pa.array(paths, pa.string())],
                                              names=["bytes", "path"]),
        "timestamp": pa.array((frame / fps).astype(np.float32)), "frame_index": pa.array(frame.astype(np.int64)),
        "episode_index": pa.array(ep), "index": pa.array(np.arange(N, dtype=np.int64)),
        "task_index": pa.array(task_index)}
    _write(pa.table(columns), root / DATA_PATH.format(chunk_index=0, file_index=0))
    lengths = np.diff(np.append(starts, N))
    episodes = {"episode_index": np.arange(len(starts), dtype=np.int64), "tasks": [[t] for t in texts],
                "length": lengths.astype(np.int64), "data/chunk_index": np.zeros(len(starts), np.int64),
                "data/file_index": np.zeros(len(starts), np.int64), "dataset_from_index": starts.astype(np.int64),
                "dataset_to_index": (starts + lengths).astype(np.int64),
                "meta/episodes/chunk_index": np.zeros(len(starts), np.int64),
                "meta/episodes/file_index": np.zeros(len(starts), np.int64),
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
    feats = features(cfg)
    stats = {"action": _stats(data["actions"][:, 0]), "observation.state": _stats(data["agent"]),
             "observation.environment_state": _stats(data["objects"]), IMAGE_KEY: _stats(data["pixels"], image=True),
             **{k: _stats(columns[k].to_numpy()) for k in DEFAULT_FEATURES}}
    info = {"codebase_version": CODEBASE_VERSION, "robot_type": "langforce_push_2d", "total_episodes": len(starts),
            "total_frames": N, "total_tasks": len(tasks), "chunks_size": 1000, "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 200, "fps": fps, "splits": {"train": f"0:{len(starts)}"},
            "data_path": DATA_PATH, "video_path": None, "features": feats}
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
    img = Image.open(io.BytesIO(cell["bytes"]) if cell.get("bytes") else root / cell["path"]).convert("RGB")
    if size and img.size != (size, size):  # e.g. LIBERO's 256 x 256 frames for a backbone that wants 32
        img = img.resize((size, size), Image.BILINEAR)
    return np.asarray(img, np.uint8)


def read_dataset(root, horizon: int, image_size: int | None = None, image_key: str | None = None,
                 action: str | None = None) -> dict:
    """A LeRobot v3 folder as toy_data.generate_dataset's dict (every key, the same dtypes): the per-frame
    actions chunked to `horizon` with action_is_pad, the task strings tokenised (toy_env.VOCAB: a word
    outside it raises naming it), the frames of `image_key` (default: the first image feature) resized to
    `image_size` (None: as stored). With `action` (toy_env.ACTIONS), a folder whose action names say the
    other semantics is refused. Video features (mp4) are not decoded here: ValueError names them."""
    root = Path(root)
    try:
        info = json.loads((root / "meta/info.json").read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"{root} is not a LeRobot dataset: meta/info.json cannot be read ({e})") from e
    if not str(info.get("codebase_version", "")).startswith("v3"):
        raise ValueError(f"{root}: codebase_version {info.get('codebase_version')!r}, this reader reads v3.x")
    feats = info["features"]
    images = [k for k, f in feats.items() if f["dtype"] == "image"]
    if image_key is None and not images:
        videos = [k for k, f in feats.items() if f["dtype"] == "video"]
        raise ValueError(f"{root} has no image feature" + (f"; its frames are videos {videos}, which this reader "
                                                         f"does not decode" if videos else ""))
    image_key = image_key or images[0]
    if feats.get(image_key, {}).get("dtype") != "image":
        raise ValueError(f"{root}: feature {image_key!r} is not an image feature ({sorted(feats)})")
    files = sorted((root / "data").glob("*/*.parquet"))
    if not files:
        raise ValueError(f"{root}: no parquet file under data/")
    table = pa.concat_tables([pq.read_table(f) for f in files]).sort_by("index")
    tasks = pq.read_table(root / "meta/tasks.parquet").to_pydict()
    text = dict(zip(tasks["task_index"], tasks["task"]))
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
    out = {"pixels": np.stack([_image(c, root, image_size) for c in table.column(image_key).to_pylist()]),
           "agent": state,
           "instruction": np.stack([toy_env.encode_instruction(text[int(t)]) for t in task_ids]),
           "episode": seg.astype(np.int64), "actions": chunks, "action_is_pad": pad}
    if "observation.environment_state" in feats:
        out["objects"] = _column(table, "observation.environment_state", np.float32).reshape(N, -1, toy_env.OBJECT_DIM)
    ep_files = sorted((root / "meta/episodes").glob("*/*.parquet"))
    episodes = {} if not ep_files else \
        pa.concat_tables([pq.read_table(f) for f in ep_files]).sort_by("episode_index").to_pydict()
    for k in EXTRA:  # the toy's own columns; a dataset made elsewhere has none
        v = np.asarray(episodes.get(f"langforce/{k}", [-1] * len(starts)), np.int64)
        out[k] = v if k == "episode_seed" else v[seg]
    return out
