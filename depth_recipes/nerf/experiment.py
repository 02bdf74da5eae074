"""``depth-recipes nerf``: one scene, one NeRF per depth source, ``results.json`` and ``report.html``.

A NeRF folder holds ``config.json`` (the protocol), ``variants/<key>/`` per depth source
(``checkpoint.pt`` while training and after, ``result.json`` and ``renders.pt`` when finished),
``results.json`` (every finished variant of the folder, keyed ``none``, ``gt`` or the run folder's
name: the last command's first, in its order, then the others a command with other ``--depth``
sources finished there) and ``report.html``. Running the same command again resumes unfinished
variants from their checkpoints and reuses finished ones (a run folder's variant only while the
run's weights are the ones it was trained on); a folder made with another protocol is refused.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import torch

from ..files import atomic_write, atomic_write_text, finite_or_null
from ..recipes.config import ConfigError
from .field_training import NerfSettings, evaluate_field, render_views, scene_rays, train_field
from .supervision import DepthSource, depth_targets, depth_weights, parse_depth_sources, true_distance
from .variant_report import write_report
from .views import load_views

__all__ = ["run_nerf"]


def _check_config(out: Path, settings: NerfSettings) -> None:
    path = out / "config.json"
    wanted = settings.to_dict()
    if path.is_file():
        saved = _read_json(path)
        differ = sorted(k for k in wanted.keys() | saved.keys() if saved.get(k) != wanted.get(k))
        if differ:
            key = differ[0]
            raise ConfigError(f"{out} holds a NeRF run with {key}={saved.get(key)!r}, not {wanted.get(key)!r} "
                             f"(see {path}): use another --out")
    else:
        atomic_write_text(path, json.dumps(wanted, indent=2) + "\n")


# What run_nerf writes in a variant's result.json (numbers null where not finite): read back on a
# rerun, a result that is not so is refused, naming the file and the field.
RESULT_FIELDS = {"psnr": "number", "ssim": "number", "depth_mae": "number", "depth_rmse": "number",
                 "depth_abs_rel": "number", "steps": "int", "train_seconds": "number", "steps_per_second": "number",
                 "source": "str", "device": "str", "supervised_fraction": "number", "source_mae": "number",
                 "depth_weights": "str?", "depth_sha256": "str?"}
RESULT_REQUIRED = ("source", "psnr", "ssim", "depth_mae", "steps", "supervised_fraction")


def _read_json(path: Path) -> dict:
    """A JSON object the command wrote (strict JSON), or DamagedFileError naming the file."""
    from ..training.run_folder import DamagedFileError, check_fields

    def refuse(constant: str) -> None:
        raise DamagedFileError(f"{path} holds {constant}, which its writer never writes: it was edited or damaged")

    try:
        value = json.loads(path.read_text(), parse_constant=refuse)
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise DamagedFileError(f"{path} cannot be read ({error}): it is damaged; delete it, or use another "
                               "--out") from error
    return check_fields(value, str(path), {}, finite=False)


def read_variant_result(path: Path) -> dict:
    """A finished variant's result.json, checked against what `run_nerf` writes."""
    from ..training.run_folder import check_fields

    return check_fields(_read_json(path), str(path), RESULT_FIELDS, required=RESULT_REQUIRED)


def number(value: float | None, spec: str) -> str:
    """A result's number formatted, ``n/a`` where it was not finite (written as null)."""
    return "n/a" if value is None else format(value, spec)


def _describe(source: DepthSource) -> str:
    return source.key if source.path is None else str(source.path.resolve())


def _weights_sha256(source: DepthSource) -> str | None:
    """SHA-256 of the bytes of the weights file a run folder's depth comes from (None for none and gt):
    a finished variant is reused only while its source's weights are these."""
    from ..training import run_weights

    if source.path is None:
        return None
    digest = hashlib.sha256()
    with open(run_weights(source.path), "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _check_reused(result: dict, source: DepthSource, result_path: Path) -> None:
    """Refuse a finished variant whose source is not ``source`` (another run folder under the same
    name, or the same folder holding other weights now)."""
    if result.get("source") != _describe(source):
        raise ConfigError(f"{result_path} holds the variant of {result.get('source')}, "
                          f"not {_describe(source)}: use another --out")
    saved = result.get("depth_sha256")
    if source.path is not None and saved is not None and saved != _weights_sha256(source):
        raise ConfigError(f"{result_path} was trained on the depth of other weights than {source.path}'s "
                          f"{depth_weights(source)} now (the run was replaced, retrained or has finished since): "
                          f"delete {result_path.parent} to train the variant again, or use another --out")


def _other_variants(out: Path, keys: set[str], log) -> tuple[dict[str, dict], dict[str, tuple]]:
    """The finished variants under ``out/variants/`` that are not in ``keys`` (another command's
    --depth sources), with their renders; one whose files cannot be read is named and left out."""
    from ..training.run_folder import DamagedFileError

    results, renders = {}, {}
    for folder in sorted((out / "variants").iterdir() if (out / "variants").is_dir() else []):
        result_path, renders_path = folder / "result.json", folder / "renders.pt"
        if folder.name in keys or not (result_path.is_file() and renders_path.is_file()):
            continue
        try:
            result = read_variant_result(result_path)
            saved = _load_renders(renders_path, folder)
        except DamagedFileError as error:
            log(f"note: {str(error).splitlines()[0]}; the variant {folder.name} is left out of results.json")
            continue
        results[folder.name], renders[folder.name] = result, saved
    if results:
        log(f"kept from earlier commands: {', '.join(results)}")
    return results, renders


def _load_renders(path: Path, folder: Path) -> tuple:
    try:
        saved = torch.load(path, weights_only=True)
        return saved["color"], saved["distance"]
    except Exception as error:  # truncated, garbage: torch's messages name no file
        from ..training.run_folder import DamagedFileError

        raise DamagedFileError(f"{path} cannot be read ({str(error).splitlines()[0][:120]}): it is "
                               f"damaged; delete {folder} to train the variant again") from error


def run_nerf(out: str | Path, settings: NerfSettings, depth: list[str], *, device: str | torch.device = "auto",
             progress: bool | None = None, log=print) -> dict[str, dict]:
    """Train and test one NeRF per depth source on ``settings.scene``; the folder's results (these
    sources' variants, then the other finished ones of the folder)."""
    from ..training import resolve_device

    sources = parse_depth_sources(list(depth))
    device = device if isinstance(device, torch.device) else resolve_device(device)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    _check_config(out, settings)
    scene = load_views(settings.scene, settings.train_views, settings.test_views, settings.size)
    rays = scene_rays(scene.train, scene.low, scene.high)
    near = rays.near.reshape(len(scene.train), -1)
    far = rays.far.reshape(len(scene.train), -1)
    results, renders, supervision = {}, {}, {}
    # Every source's targets before any variant trains: a diverged run is refused at once.
    weights_sha256 = {source.key: _weights_sha256(source) for source in sources}  # the weights the targets are of
    all_targets = {source.key: depth_targets(source, scene.train, near, far, device) for source in sources}
    for source in sources:
        folder = out / "variants" / source.key
        folder.mkdir(parents=True, exist_ok=True)
        targets = all_targets[source.key]
        if targets is not None:
            supervision[source.key] = (targets[0][0], targets[1][0])
        result_path, renders_path = folder / "result.json", folder / "renders.pt"
        if result_path.is_file() and renders_path.is_file():
            result = read_variant_result(result_path)
            _check_reused(result, source, result_path)
            log(f"{source.key}: finished earlier ({result_path})")
            results[source.key], renders[source.key] = result, _load_renders(renders_path, folder)
            continue
        flat = None if targets is None else (targets[0].reshape(-1), targets[1].reshape(-1))
        field, stats = train_field(settings, scene, rays, flat, folder, device, progress=progress,
                                   desc=f"nerf {source.key}")
        colors, distances = render_views(field, settings, scene.test, scene.low, scene.high, device)
        result = evaluate_field(colors, distances, scene.test)
        result.update(steps=stats["steps"], train_seconds=stats["train_seconds"],
                      steps_per_second=stats["steps"] / max(stats["train_seconds"], 1e-9),
                      source=_describe(source), device=str(device))
        if source.path is not None:
            result["depth_weights"] = depth_weights(source)  # checkpoint.pt: an unfinished run's
            result["depth_sha256"] = weights_sha256[source.key]
        if targets is not None:
            distance, mask = targets
            truth = torch.stack([true_distance(v).reshape(-1) for v in scene.train])
            result["supervised_fraction"] = float(mask.float().mean())
            result["source_mae"] = float((distance - truth).abs()[mask].mean()) if mask.any() else None
        else:
            result["supervised_fraction"], result["source_mae"] = 0.0, None
        result["losses"] = stats["losses"]
        rendered = {"color": colors, "distance": distances}
        atomic_write(renders_path, lambda p, rendered=rendered: torch.save(rendered, p))
        result = finite_or_null(result)
        atomic_write_text(result_path, json.dumps(result, indent=2, allow_nan=False) + "\n")
        log(f"{source.key}: psnr {number(result['psnr'], '.2f')} ssim {number(result['ssim'], '.4f')} depth_mae "
            f"{number(result['depth_mae'], '.3f')} m ({stats['steps']} steps, {stats['train_seconds']:.0f} s)")
        results[source.key], renders[source.key] = result, (colors, distances)
    others, other_renders = _other_variants(out, set(results), log)
    results.update(others)
    renders.update(other_renders)
    summary = {k: {m: v for m, v in r.items() if m != "losses"} for k, r in results.items()}
    atomic_write_text(out / "results.json", json.dumps(summary, indent=2, allow_nan=False) + "\n")
    write_report(out / "report.html", scene.name, settings.to_dict(), summary, renders, scene.test,
                 (scene.train[0], supervision))
    return summary
