"""``z3d view``: a local web viewer (viser) with a virtual camera and the depth Z3D synthesises for it.

    z3d view                                   # a bundled demo room, the toy models
    z3d view SCENE_DIR --model RUN/model       # a z3d scene directory, any Z3D pipeline or bundle
    z3d view --images a.png b.png --targets targets.json   # the inputs of `z3d predict`

It serves on 127.0.0.1 (``--port``, default a free port) and prints the URL; Ctrl+C (SIGINT) or
SIGTERM stops it cleanly. Inputs are checked before anything starts (a bad one is a one-line
error naming the file and field); a model that does not load is reported on the command line
and in the viewer, which still shows the scene. See ``docs/viewer.md``.
"""

from __future__ import annotations

import math
import signal
import socket
import sys
import threading
from pathlib import Path

import typer


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _check_port(port: int, option: str) -> None:
    """Fail when something listens on ``port`` (viser would quietly take the next one)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError as err:
            raise ValueError(f"{option}: 127.0.0.1:{port} is not available ({err.strerror})") from None


def _rescale_K(K, size: tuple[int, int], to: tuple[int, int]):
    """``K`` of a ``size = (W, H)`` image on a ``to = (W', H')`` image (integer pixel centres)."""
    import numpy as np

    sx, sy = to[0] / size[0], to[1] / size[1]
    K = np.array(K, dtype=np.float64)
    K[0, :] *= sx
    K[1, :] *= sy
    K[0, 2] += 0.5 * sx - 0.5
    K[1, 2] += 0.5 * sy - 0.5
    return K


def _image_inputs(images: list[Path], targets: Path):
    """:class:`ViewerInputs` from ``z3d predict``'s inputs, read by its own parsers."""
    import numpy as np

    from z3d.cli.predict import read_targets
    from z3d.pipeline import read_source_images
    from z3d.viewer.inputs import NamedCamera, ViewerInputs

    pils = read_source_images(images, field="--images")
    target_set = read_targets(targets, image_names=[p.name for p in images])
    W, H = pils[0].size
    cameras = []
    for name, pose, K, (w, h) in zip(
        target_set.names, target_set.cam_from_world, target_set.K, target_set.sizes
    ):
        if abs(w / h - W / H) > 1e-3:
            raise ValueError(
                f"{targets}: target {name!r} is {w}x{h}; its aspect ratio differs from the source images' {W}x{H}"
            )
        cameras.append(NamedCamera(name=name, cam_from_world=pose, K=_rescale_K(K, (w, h), (W, H))))
    src = target_set.source_cam_from_world
    return ViewerInputs(
        name=", ".join(p.name for p in images),
        images=tuple(pils),
        image_names=tuple(p.name for p in images),
        source_cam_from_world=None if src is None else np.asarray(src, dtype=np.float64),
        source_K=None,
        cameras=tuple(cameras),
        metric_scale=target_set.metric_scale,
    )


def _saver(png_scale: float):
    """Writes a viewer prediction with ``z3d predict``'s writers (npy, 16-bit png, colour png, ply)."""
    from z3d.cli.predict import TargetSet, write_outputs

    def save(directory: Path, pred, name: str) -> None:
        W, H = pred.record.image_size[1], pred.record.image_size[0]
        targets = TargetSet(
            names=(name,),
            cam_from_world=pred.request.cam_from_world[None],
            K=pred.request.K[None],
            sizes=((W, H),),
        )
        write_outputs(directory, pred.record, targets, png_scale=png_scale)

    return save


def view(
    paths: list[Path] | None = typer.Argument(
        None,
        help="a z3d scene directory (default: a bundled demo room); with --images: further source images",
    ),
    images: list[Path] | None = typer.Option(None, "--images", help="source images, as for `z3d predict`"),
    targets: Path | None = typer.Option(
        None, "--targets", help="targets.json / transforms.json / COLMAP (with --images)"
    ),
    model: str = typer.Option("toy", "--model", help="a Z3D pipeline directory, a model bundle, or 'toy'"),
    port: int = typer.Option(0, "--port", min=0, max=65535, help="port on 127.0.0.1 (default: a free one)"),
    samples: int = typer.Option(
        4, "--samples", min=1, help="Z3D samples; their per-pixel std is the uncertainty"
    ),
    steps: int | None = typer.Option(
        None, "--steps", min=1, help="Euler steps to start with (default: DEFAULT_NUM_STEPS, 4)"
    ),
    seed: int = typer.Option(0, "--seed", help="noise seed (one camera, one prediction)"),
    sources: str | None = typer.Option(None, "--sources", help="source view indices of a scene, e.g. 0,6"),
    out: Path = typer.Option(Path("z3d_view"), "--out", help="where the save buttons write (new files only)"),
    png_scale: float = typer.Option(1000.0, "--png-scale", help="saved 16-bit PNG = round(depth * this)"),
    device: str = typer.Option("cpu", "--device", help="torch device"),
    threads: int | None = typer.Option(None, "--threads", min=1, help="torch CPU threads (default: torch's)"),
    control_port: int | None = typer.Option(
        None,
        "--control-port",
        min=0,
        max=65535,
        help="also serve the scripting endpoint here (0: a free port)",
    ),
) -> None:
    """Explore a scene in the browser: drag a virtual camera, see the depth Z3D predicts for it."""
    try:
        paths = list(paths or [])
        if images:
            images, scene = [*images, *paths], None  # `--images a.png b.png`, as for `z3d predict`
        elif len(paths) > 1:
            raise ValueError(
                f"SCENE: one scene directory, got {len(paths)} paths (source images go after --images)"
            )
        else:
            scene = paths[0] if paths else None
        if bool(images) != (targets is not None):
            raise ValueError("--images and --targets: give both (the inputs of `z3d predict`) or neither")
        if not (png_scale > 0 and math.isfinite(png_scale)):
            raise ValueError(f"--png-scale: must be a positive number, got {png_scale}")
        for value, option in ((port, "--port"), (control_port, "--control-port")):
            if value:
                _check_port(value, option)
        views = None
        if sources is not None:
            try:
                views = [int(v) for v in sources.split(",") if v.strip()]
            except ValueError:
                raise ValueError(
                    f"--sources: {sources!r} is not a comma-separated list of view indices"
                ) from None
        from z3d.viewer.inputs import default_scene_dir, inputs_from_scene

        if images:
            inputs = _image_inputs(list(images), targets)  # type: ignore[arg-type]
        else:
            inputs = inputs_from_scene(
                scene if scene is not None else default_scene_dir(), source_views=views
            )
    except (ValueError, FileNotFoundError) as err:
        raise typer.BadParameter(str(err)) from None

    from z3d.utils.runtime import RuntimeConfig, setup_runtime
    from z3d.viewer.app import ViewerApp
    from z3d.viewer.control import ControlServer
    from z3d.viewer.engine import DEFAULT_NUM_STEPS, ViewerModels

    setup_runtime(RuntimeConfig(seed=seed, num_threads=threads))
    stop = threading.Event()  # set by SIGINT / SIGTERM, also while the model loads
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    models, model_error = None, None
    try:
        models = ViewerModels(model, inputs, device=device)
    except Exception as err:  # any failure to load is reported, and the scene is still served
        model_error = f"--model {model}: could not load ({type(err).__name__}: {err})"
        typer.echo(f"z3d view: {model_error}", err=True)
    app = ViewerApp(
        inputs, models=models, model_error=model_error, port=port or _free_port(), num_samples=samples,
        num_steps=steps or DEFAULT_NUM_STEPS, seed=seed, out_dir=out, save_prediction=_saver(png_scale),
    )  # fmt: skip
    control = None
    try:
        if control_port is not None:
            control = ControlServer(app, port=control_port)
        typer.echo(f"z3d view: serving {app.url} (Ctrl+C to stop)")
        if control is not None:
            typer.echo(f"z3d view: control endpoint http://127.0.0.1:{control.port}/state")
        sys.stdout.flush()
        while not stop.wait(0.5):
            pass
    finally:
        if control is not None:
            control.stop()
        app.stop()
        typer.echo("z3d view: stopped")
