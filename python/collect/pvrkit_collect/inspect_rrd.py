"""`python -m pvrkit_collect inspect --spec FILE --out FILE.rrd`: the rerun recording of `pvrkit inspect`.

`pvrkit inspect` (src/commands/inspect.rs) checks the episodes and caches and
computes the numbers (3-D PCA per PVR, cosine similarity to the next frame,
progress, actions, proprio) into a JSON spec; this module reads the camera
frames from the episodes' MCAP files and logs it all with the rerun SDK on one
sequence timeline, `step`.

Entity layout, under `<episode id>/` when the spec holds several episodes:

    camera/<camera>          Image, one per step
    progress, success        Scalars, one per step
    action/{x,y,z,gripper}   Scalars, one per step
    proprio/{x,y,z,gripper}  Scalars, one per step (observation[0:4]: hand xyz, gripper)
    <pvr>/pca/points         Points3D, static: every frame, coloured by progress
    <pvr>/pca/path           LineStrips3D, static: consecutive frames joined, coloured by progress
    <pvr>/pca/current        Points3D, one per step: the frame of that step
    <pvr>/cosine_next        Scalars, steps 0..L-2: cos(f_n, f_n+1)
    <pvr>/info               TextDocument, static: cache, key, dimension, explained variance

The file is written next to `--out` under a temporary name and renamed into
place once rerun has finished it, so `--out` is either complete or absent.
"""

from __future__ import annotations

import argparse
import os
import uuid
from pathlib import Path

import numpy as np

from .errors import UsageError
from .spec import read_spec
from .writing import Write, fsync_directory, fsync_file

#: The four components of actions and proprio (data/README.md, `pvrkit.Step`).
AXES = ("x", "y", "z", "gripper")

#: Viridis at 9 evenly spaced stops (sRGB), interpolated linearly: readable on
#: rerun's dark background and monotone in lightness, so progress reads as a gradient.
_VIRIDIS = np.array(
    [
        [68, 1, 84],
        [71, 44, 122],
        [59, 81, 139],
        [44, 113, 142],
        [33, 144, 141],
        [39, 173, 129],
        [92, 200, 99],
        [170, 220, 50],
        [253, 231, 37],
    ],
    dtype=np.float64,
)

#: Marker sizes in UI points (rerun reads negative radii as screen-space sizes):
#: PCA coordinates have no common scale across PVRs.
POINT_RADIUS = -3.0
CURRENT_RADIUS = -8.0
LINE_RADIUS = -1.5


def add_parser(commands) -> None:
    parser = commands.add_parser("inspect", help="write a rerun recording (.rrd) from a `pvrkit inspect` spec")
    parser.add_argument("--spec", required=True, type=Path, help="the JSON spec `pvrkit inspect` writes")
    parser.add_argument("--out", required=True, type=Path, help="the rerun recording to write (.rrd)")
    parser.set_defaults(run=run)


def progress_colors(progress) -> np.ndarray:
    """RGB uint8 per value in [0, 1] (clipped), from the viridis stops."""
    values = np.clip(np.asarray(progress, dtype=np.float64), 0.0, 1.0) * (len(_VIRIDIS) - 1)
    low = np.minimum(np.floor(values).astype(int), len(_VIRIDIS) - 2)
    weight = (values - low)[:, None]
    rgb = _VIRIDIS[low] * (1.0 - weight) + _VIRIDIS[low + 1] * weight
    return np.round(rgb).astype(np.uint8)


def run(args: argparse.Namespace) -> int:
    import rerun as rr  # here, so `record` never pays for importing it

    spec = load_spec(args.spec)
    out: Path = args.out
    if out.suffix != ".rrd":
        raise UsageError(f"--out {out}: a rerun recording must end in .rrd")
    if not out.parent.is_dir():
        raise UsageError(f"--out {out}: the directory {out.parent} does not exist")
    partial = out.with_name(f".{out.name}.partial-{os.getpid()}")
    episodes = spec["episodes"]
    # Raise on data rerun cannot log, rather than warn and write an incomplete file.
    rr.set_strict_mode(True)
    try:
        rec = rr.RecordingStream("pvrkit_inspect", recording_id=uuid.uuid4())
        # `step` is the only timeline: log wall-clock time and log ticks say nothing here.
        rec.set_log_time_enabled(False)
        rec.set_log_tick_enabled(False)
        write = Write(out)
        with rec:
            rec.save(partial, default_blueprint=blueprint(rr, episodes))
            rec.send_recording_name(", ".join(episode["id"] for episode in episodes))
            for episode in episodes:
                log_episode(rr, rec, episode)
            write.reached("during-write")
        fsync_file(partial)
        write.reached("before-rename")
        os.replace(partial, out)
        fsync_directory(out.parent)
        write.reached("after-rename")
    except OSError as error:
        raise UsageError(f"cannot write {out}: {error.strerror or error}") from None
    finally:
        partial.unlink(missing_ok=True)
    print(f"wrote {out} ({len(episodes)} episode(s)); open it with `rerun {out}`")
    return 0


def load_spec(path: Path) -> dict:
    spec = read_spec(path, "inspection")
    episodes = spec.get("episodes") if isinstance(spec, dict) else None
    if not episodes:
        raise UsageError(f"{path}: no episodes in the spec")
    for episode in episodes:
        length = episode["length"]
        for key in ("progress", "action", "proprio", "success"):
            if len(episode[key]) != length:
                raise UsageError(f"{path}: episode {episode['id']}: {len(episode[key])} {key} values for {length} steps")
        for pvr in episode["pvrs"]:
            if len(pvr["pca"]) != length or len(pvr["cosine_next"]) != max(length - 1, 0):
                raise UsageError(f"{path}: episode {episode['id']}, {pvr['name']}: rows do not match its {length} steps")
    return spec


def log_episode(rr, rec, episode: dict) -> None:
    prefix = episode["prefix"] + "/" if episode["prefix"] else ""
    length = episode["length"]
    steps = np.arange(length)

    def scalars(path: str, at, values) -> None:
        rec.send_columns(
            prefix + path,
            indexes=[rr.TimeColumn("step", sequence=at)],
            columns=rr.Scalars.columns(scalars=np.asarray(values, dtype=np.float64)),
        )

    scalars("progress", steps, episode["progress"])
    scalars("success", steps, np.asarray(episode["success"], dtype=np.float64))
    for group in ("action", "proprio"):
        values = np.asarray(episode[group], dtype=np.float64).reshape(length, len(AXES))
        for column, axis in enumerate(AXES):
            scalars(f"{group}/{axis}", steps, values[:, column])

    colors = progress_colors(episode["progress"])
    for pvr in episode["pvrs"]:
        root = f"{prefix}{pvr['name']}"
        coords = np.asarray(pvr["pca"], dtype=np.float32).reshape(length, 3)
        rec.log(f"{root}/pca/points", rr.Points3D(coords, colors=colors, radii=POINT_RADIUS), static=True)
        if length > 1:
            segments = np.stack([coords[:-1], coords[1:]], axis=1)
            rec.log(f"{root}/pca/path", rr.LineStrips3D(segments, colors=colors[:-1], radii=LINE_RADIUS), static=True)
        for n in range(length):
            rec.set_time("step", sequence=n)
            rec.log(f"{root}/pca/current", rr.Points3D(coords[n : n + 1], colors=colors[n : n + 1], radii=CURRENT_RADIUS))
        # A zero feature vector has no cosine (null in the spec): that step is left out.
        defined = [(n, value) for n, value in enumerate(pvr["cosine_next"]) if value is not None]
        if defined:
            at, values = zip(*defined)
            scalars(f"{pvr['name']}/cosine_next", np.asarray(at), values)
        rec.log(f"{root}/info", rr.TextDocument(info_text(episode, pvr), media_type=rr.MediaType.MARKDOWN), static=True)

    log_frames(rr, rec, episode, prefix)


def info_text(episode: dict, pvr: dict) -> str:
    ratios = ", ".join(f"{ratio:.3f}" for ratio in pvr["explained_variance_ratio"])
    return "\n".join(
        [
            f"# {pvr['pvr']} on {episode['id']}",
            "",
            f"- cache: `{pvr['cache']}` (key {pvr['key_hash']})",
            f"- camera: {pvr['camera']}, {pvr['feature_dim']}-d features, {episode['length']} frames",
            f"- PCA: explained variance ratio of the 3 components: {ratios}",
            "- points coloured by progress n / (L - 1), viridis: dark purple at the start, yellow at the end",
        ]
    )


def log_frames(rr, rec, episode: dict, prefix: str) -> None:
    """Streams the episode's camera frames into the recording, one per step."""
    from mcap.exceptions import EndOfFile, McapError
    from mcap.reader import NonSeekingReader
    from mcap_protobuf.decoder import DecoderFactory

    path = Path(episode["mcap"])
    length = episode["length"]
    topics = {f"/camera/{camera}/image": camera for camera in episode["cameras"]}
    seen = {camera: set() for camera in episode["cameras"]}
    try:
        with path.open("rb") as stream:
            # Read front to back, in file order: a cut-off file (no summary) still yields its
            # complete chunks, the steps the cache was encoded from (sorting by log time would
            # read the whole file first, and lose it all at the cut).
            reader = NonSeekingReader(stream, validate_crcs=True, decoder_factories=[DecoderFactory()])
            messages = reader.iter_decoded_messages(topics=list(topics), log_time_order=False)
            try:
                for _, channel, message, image in messages:
                    camera = topics[channel.topic]
                    step = message.sequence
                    if step >= length or step in seen[camera]:
                        continue
                    if image.encoding != "rgb8" or len(image.data) != image.height * image.width * 3:
                        raise UsageError(
                            f"{path}: step {step} of camera {camera} is not a {image.width}x{image.height} rgb8 frame"
                        )
                    pixels = np.frombuffer(image.data, dtype=np.uint8).reshape(image.height, image.width, 3)
                    rec.set_time("step", sequence=step)
                    rec.log(f"{prefix}camera/{camera}", rr.Image(pixels, color_model="RGB"))
                    seen[camera].add(step)
            except EndOfFile:
                pass
    except OSError as error:
        raise UsageError(f"cannot read {path}: {error.strerror}") from None
    except McapError as error:
        raise UsageError(f"{path}: unreadable MCAP: {error}") from None
    for camera, steps in seen.items():
        if len(steps) != length:
            raise UsageError(f"{path}: camera {camera} has {len(steps)} of the {length} frames the caches hold")


def blueprint(rr, episodes: list[dict]):
    """One tab per episode: the cameras and the PVRs' 3-D trajectories side by side, plots below."""
    rrb = rr.blueprint
    tabs = []
    for episode in episodes:
        prefix = "/" + episode["prefix"] if episode["prefix"] else ""
        cameras = [rrb.Spatial2DView(origin=f"{prefix}/camera/{camera}", name=camera) for camera in episode["cameras"]]
        trajectories = [
            rrb.Spatial3DView(origin=f"{prefix}/{pvr['name']}/pca", name=f"{pvr['name']} PCA") for pvr in episode["pvrs"]
        ]
        cosine = rrb.TimeSeriesView(
            origin=prefix or "/",
            contents=[f"{prefix}/{pvr['name']}/cosine_next" for pvr in episode["pvrs"]],
            name="cosine to next frame",
        )
        plots = [
            cosine,
            rrb.TimeSeriesView(origin=f"{prefix}/action", name="action"),
            rrb.TimeSeriesView(origin=f"{prefix}/proprio", name="proprio"),
            rrb.TimeSeriesView(
                origin=prefix or "/", contents=[f"{prefix}/progress", f"{prefix}/success"], name="progress, success"
            ),
        ]
        tabs.append(
            rrb.Vertical(
                rrb.Horizontal(*cameras, *trajectories),
                rrb.Horizontal(*plots),
                row_shares=[3, 2],
                name=episode["id"],
            )
        )
    return rrb.Blueprint(tabs[0] if len(tabs) == 1 else rrb.Tabs(*tabs), collapse_panels=False)
