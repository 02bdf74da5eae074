"""The ImageNet stand-in: its images, its pretraining, the weights file DepthNet loads, the cache."""

import dataclasses
import os
import threading
import time
from pathlib import Path

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from safetensors.torch import load_file

from depth_recipes import standin
from depth_recipes.cli import main
from depth_recipes.models import DepthNet
from depth_recipes.seeds import generator_of
from depth_recipes.standin import (
    CLASSES,
    COLOURS,
    SHAPES,
    TEXTURES,
    StandinSettings,
    heldout_set,
    make_standin,
    pretrain_standin,
    read_standin_report,
    render_batch,
    resolve_pretrained_path,
    standin_path,
)

TINY = dict(size=32, steps=2, batch_size=4, heldout=8)


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


# ---------------------------------------------------------------------------------------------
# The images


def test_the_classes_are_shape_texture_colour():
    assert len(CLASSES) == len(set(CLASSES)) == len(SHAPES) * len(TEXTURES) * len(COLOURS) == 64
    assert CLASSES[0] == "disc/plain/warm" and CLASSES[-1] == "crescent/zigzag/cool"


@given(batch=st.integers(1, 3), size=st.integers(8, 40), seed=st.integers(0, 2**31 - 1))
def test_render_batch_shapes_range_and_determinism(batch, size, seed):
    images, labels, masks = render_batch(batch, size, _gen(seed), with_masks=True)
    assert images.shape == (batch, 3, size, size) and images.dtype == torch.float32
    assert labels.shape == (batch,) and labels.dtype == torch.int64
    assert masks.shape == (batch, size, size)
    assert 0 <= images.min() and images.max() <= 1 and 0 <= masks.min() and masks.max() <= 1
    assert ((0 <= labels) & (labels < len(CLASSES))).all()
    again = render_batch(batch, size, _gen(seed), with_masks=True)
    assert all(torch.equal(a, b) for a, b in zip((images, labels, masks), again, strict=True))


def test_render_batch_differs_by_seed_and_along_a_stream():
    g = _gen(0)
    first, second = render_batch(4, 32, g)[0], render_batch(4, 32, g)[0]
    assert not torch.equal(first, second)
    assert not torch.equal(first, render_batch(4, 32, _gen(1))[0])


def test_the_large_object_is_large_and_of_its_colour_class():
    images, labels, masks = render_batch(256, 48, _gen(3), with_masks=True)
    coverage = masks.mean((1, 2))
    # radius 0.3-0.6 of the half-width: a few % to a third of the frame, never a clutter speck
    assert coverage.min() > 0.02 and coverage.max() < 0.5
    inside = masks > 0.99
    mean = (images * inside[:, None]).sum((2, 3)) / inside.sum((1, 2))[:, None]
    warm = labels % len(COLOURS) == COLOURS.index("warm")
    # warm hues (red to yellow) have more red than blue; cool ones (cyan to violet) more blue
    assert (mean[warm, 0] > mean[warm, 2]).all() and (mean[~warm, 2] > mean[~warm, 0]).all()


@pytest.mark.parametrize("shape", SHAPES)
def test_every_shape_is_inside_its_circumradius_and_unlike_the_others(shape):
    line = torch.linspace(-1.5, 1.5, 151)
    y, x = torch.meshgrid(line, line, indexing="ij")
    masks = {s: standin.images._inside(i, x, y) for i, s in enumerate(SHAPES)}
    mask = masks[shape]
    assert mask.any() and not mask[x * x + y * y > 1.0001].any()
    for other, other_mask in masks.items():
        if other != shape:  # at least 5 % of the disc's area apart
            assert (mask ^ other_mask).float().sum() > 0.05 * masks["disc"].float().sum()


def test_render_batch_rejects_bad_sizes():
    with pytest.raises(ValueError, match="Invalid batch_size: 0"):
        render_batch(0, 32, _gen())
    with pytest.raises(ValueError, match="Invalid size: 4"):
        render_batch(2, 4, _gen())


def test_the_heldout_set_is_fixed_and_not_a_training_stream():
    images, labels = heldout_set(32, 300)
    assert images.shape == (300, 3, 32, 32) and labels.shape == (300,)
    again = heldout_set(32, 300)
    assert torch.equal(images, again[0]) and torch.equal(labels, again[1])
    train = render_batch(300, 32, generator_of("standin", "train", 0, 32))[0]
    assert torch.cdist(images.flatten(1), train.flatten(1)).min() > 1  # no image in common


# ---------------------------------------------------------------------------------------------
# Settings


def test_settings_hash_names_every_setting():
    base = StandinSettings("resnet18")
    assert base.hash == StandinSettings("resnet18").hash and len(base.hash) == 12
    changes = dict(encoder="resnet34", size=48, steps=10, seed=1, batch_size=32, lr=1e-3, weight_decay=0.0,
                   layer_scale_init=0.5, heldout=100)
    assert set(changes) == {f.name for f in dataclasses.fields(StandinSettings)}
    hashes = {dataclasses.replace(base, **{k: v}).hash for k, v in changes.items()}
    assert len(hashes) == len(changes) and base.hash not in hashes


def test_defaults_per_encoder_family():
    assert StandinSettings("resnet18") == StandinSettings("resnet18", steps=400, lr=2e-3)
    assert StandinSettings("convnext_atto") == StandinSettings("convnext_atto", steps=600, lr=2e-3)
    assert StandinSettings("resnet18", steps=7).steps == 7


def test_convnexts_get_a_layer_scale_that_trains_and_resnets_none():
    assert StandinSettings("convnext_atto").layer_scale_init == 0.1
    assert StandinSettings("convnext_atto", layer_scale_init=1.0).layer_scale_init == 1.0
    assert StandinSettings("resnet18").layer_scale_init is None


@pytest.mark.parametrize("key, value, message", [
    ("encoder", "resnet_nope", "Unknown encoder 'resnet_nope'"), ("size", 16, "Invalid size: 16"),
    ("steps", 0, "Invalid steps: 0"), ("batch_size", 1, "Invalid batch_size: 1"), ("lr", 0.0, "Invalid lr: 0.0"),
    ("lr", float("nan"), "Invalid lr: nan"), ("weight_decay", -1.0, "Invalid weight_decay: -1.0"),
    ("layer_scale_init", 0.0, "Invalid layer_scale_init: 0.0"), ("heldout", 0, "Invalid heldout: 0")])
def test_settings_reject_bad_values(key, value, message):
    kwargs = {"encoder": "resnet18", key: value}
    with pytest.raises(ValueError, match=message):
        StandinSettings(**kwargs)


def test_a_layer_scale_for_an_encoder_without_one_is_an_error(tmp_path):
    with pytest.raises(ValueError, match="Invalid layer_scale_init for 'resnet18'"):
        make_standin("resnet18", out=tmp_path / "w.safetensors", layer_scale_init=0.1, **TINY)
    assert not (tmp_path / "w.safetensors").exists()


# ---------------------------------------------------------------------------------------------
# Pretraining and the weights file


def test_pretraining_is_deterministic_per_seed_and_leaves_the_global_rng_alone(tmp_path):
    state = torch.get_rng_state()
    reports = [pretrain_standin(StandinSettings("resnet18", seed=seed, **TINY), tmp_path / f"{name}.safetensors")
               for name, seed in (("a", 0), ("b", 0), ("c", 1))]
    assert torch.equal(torch.get_rng_state(), state)
    a, b, c = (load_file(tmp_path / f"{name}.safetensors") for name in "abc")
    assert a.keys() == b.keys() == c.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not all(torch.equal(a[k], c[k]) for k in a if a[k].is_floating_point())
    assert reports[0]["accuracy"] == reports[1]["accuracy"]
    assert read_standin_report(tmp_path / "a.safetensors") == reports[0]


def test_the_report(tmp_path):
    settings = StandinSettings("resnet18", **TINY)
    report = pretrain_standin(settings, tmp_path / "w.safetensors")
    assert report["settings"] == settings.to_dict() and report["hash"] == settings.hash
    assert report["classes"] == 64 and report["chance"] == 1 / 64
    for key in ("accuracy", "shape_accuracy", "texture_accuracy", "colour_accuracy"):
        assert 0 <= report[key] <= 1 and report[key] * TINY["heldout"] == round(report[key] * TINY["heldout"])
    assert report["seconds"] >= report["train_seconds"] > 0 and report["threads"] == torch.get_num_threads()
    assert report["cpu_seconds"] > 0
    assert (tmp_path / "w.safetensors").stat().st_mode & 0o777 == 0o644  # readable in a shared cache


class _Oracle(torch.nn.Module):
    """Predicts a function of the true label, which it reads from a lookup of the images."""

    def __init__(self, images, labels, relabel):
        super().__init__()
        self.table = {img.sum().item(): relabel(int(label)) for img, label in zip(images, labels, strict=True)}

    def forward(self, x):
        return torch.nn.functional.one_hot(torch.tensor([self.table[i.sum().item()] for i in x]), len(CLASSES)).float()


def test_the_accuracy_per_factor():
    images, labels = heldout_set(32, 64)
    def identity(x):
        return x

    assert standin.pretraining._accuracy(_Oracle(images, labels, lambda c: c), identity, images, labels) == {
        "accuracy": 1.0, "shape_accuracy": 1.0, "texture_accuracy": 1.0, "colour_accuracy": 1.0}
    other_colour = _Oracle(images, labels, lambda c: c ^ 1)
    flipped = standin.pretraining._accuracy(other_colour, identity, images, labels)
    assert flipped == {"accuracy": 0.0, "shape_accuracy": 1.0, "texture_accuracy": 1.0, "colour_accuracy": 0.0}


@pytest.mark.slow
def test_a_short_pretraining_learns_the_colour_classes(tmp_path):
    # The cheapest factor to learn: a model that trains at all lifts it well above chance in 40 steps.
    report = pretrain_standin(StandinSettings("convnext_atto", size=32, steps=40, batch_size=32, heldout=256),
                              tmp_path / "w.safetensors")
    assert report["colour_accuracy"] > 0.65  # chance: 0.5 ± 0.03 over 256 images


def _encoder_tensors_match(net, weights):
    """Every tensor of DepthNet's features_only encoder equals the file's (timm loads such
    files with strict=False: a key it silently skipped would keep its random init)."""
    matched = 0
    for key, value in net.encoder.state_dict().items():
        source = key if key in weights else key.replace("_", ".", 1)  # ConvNeXt: stages_0 ← stages.0
        assert torch.equal(value, weights[source]), key
        matched += 1
    return matched


@pytest.mark.parametrize("encoder", ["resnet18", "convnext_atto"])
def test_depthnet_loads_the_standin_through_timm(tmp_path, encoder):
    path = make_standin(encoder, out=tmp_path / "w.safetensors", **TINY)
    weights = load_file(path)
    assert any(k.endswith("fc.weight") for k in weights)  # the full model, classifier included
    net = DepthNet(encoder, pretrained_path=path)
    assert _encoder_tensors_match(net, weights) == len(net.encoder.state_dict())
    if encoder == "convnext_atto":  # the stand-in's layer scales, not timm's 1e-6
        gammas = [v for k, v in net.encoder.state_dict().items() if k.endswith("gamma")]
        assert gammas and all(g.abs().mean() > 1e-3 for g in gammas)
    random = DepthNet(encoder)
    assert not torch.equal(random.encoder.state_dict()[next(iter(random.encoder.state_dict()))],
                           net.encoder.state_dict()[next(iter(net.encoder.state_dict()))])
    assert net.eval()(torch.rand(1, 3, 64, 64)).shape == (1, 1, 64, 64)


# ---------------------------------------------------------------------------------------------
# The cache, the lock, atomic writes


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("DEPTH_RECIPES_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache" / "encoders"


@pytest.fixture
def fake_training(monkeypatch):
    """pretrain_standin replaced by an untrained classifier written the same way, counted."""
    calls = []

    def fake(settings, out):
        calls.append(settings)
        time.sleep(0.2)  # long enough for concurrent callers to pile up on the lock
        model = standin.pretraining._create_classifier(settings)
        report = {"hash": settings.hash, "settings": settings.to_dict(), "accuracy": 0.0, "chance": 1 / 64}
        standin.pretraining._save_weights(model.state_dict(), out, report)

    monkeypatch.setattr(standin.cache, "pretrain_standin", fake)
    return calls


def test_cache_dir_default(monkeypatch):
    monkeypatch.delenv("DEPTH_RECIPES_CACHE", raising=False)
    assert standin.cache_dir() == Path.home() / ".cache" / "depth_recipes" / "encoders"


def test_resolve_passes_paths_through():
    assert resolve_pretrained_path(None, "resnet18") is None
    assert resolve_pretrained_path("weights/r18.pt", "resnet18") == "weights/r18.pt"
    assert resolve_pretrained_path(Path("a/b.safetensors"), "resnet18") == "a/b.safetensors"


def test_resolve_standin_makes_the_default_stand_in_once_and_depthnet_loads_it(cache, fake_training):
    path = resolve_pretrained_path("standin", "resnet18")
    expected = cache / f"resnet18-standin-{StandinSettings('resnet18').hash}.safetensors"
    assert path == str(expected) == str(standin_path(StandinSettings("resnet18")))
    assert resolve_pretrained_path("standin", "resnet18") == path
    assert [s.encoder for s in fake_training] == ["resnet18"] and fake_training[0] == StandinSettings("resnet18")
    assert _encoder_tensors_match(DepthNet("resnet18", pretrained_path=path), load_file(path)) > 0


def test_concurrent_callers_train_once(cache, fake_training):
    paths, errors = [], []

    def ask():
        try:
            paths.append(make_standin("resnet18", **TINY))
        except Exception as error:  # surfaced below
            errors.append(error)

    threads = [threading.Thread(target=ask) for _ in range(4)]  # flock: each open() is its own lock
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors and len(fake_training) == 1 and len(set(paths)) == 1 and paths[0].is_file()
    assert sorted(p.name for p in cache.iterdir()) == sorted([paths[0].name, paths[0].name + ".lock"])


def test_a_failed_write_leaves_no_file_and_the_next_call_trains(cache, fake_training, monkeypatch):
    import safetensors.torch

    real = safetensors.torch.save_file

    def torn(tensors, filename, metadata=None):
        with open(filename, "wb") as f:
            f.write(b"half a file")
        raise OSError("disk full")

    monkeypatch.setattr(safetensors.torch, "save_file", torn)
    with pytest.raises(OSError, match="disk full"):
        make_standin("resnet18", **TINY)
    assert [p.name for p in cache.iterdir()] == [f"resnet18-standin-{StandinSettings('resnet18', **TINY).hash}"
                                                 ".safetensors.lock"]
    monkeypatch.setattr(safetensors.torch, "save_file", real)
    assert make_standin("resnet18", **TINY).is_file() and len(fake_training) == 2


def test_an_out_file_of_other_settings_or_format_is_an_error(tmp_path):
    out = tmp_path / "w.safetensors"
    make_standin("resnet18", out=out, **TINY)
    assert make_standin("resnet18", out=out, **TINY) == out  # the same settings: reused
    with pytest.raises(ValueError, match=f"{out} holds a stand-in with other settings"):
        make_standin("resnet18", out=out, **{**TINY, "seed": 1})
    foreign = tmp_path / "foreign.safetensors"
    foreign.write_bytes(b"not safetensors")
    with pytest.raises(ValueError, match=f"Not a safetensors file: {foreign}"):
        make_standin("resnet18", out=foreign, **TINY)
    with pytest.raises(FileNotFoundError, match=f"Stand-in weights file not found: {tmp_path / 'none'}"):
        read_standin_report(tmp_path / "none")


# ---------------------------------------------------------------------------------------------
# The command line


def test_cli_pretrain_encoder_prints_the_weights_path(tmp_path, capsys):
    out = tmp_path / "r18.safetensors"
    assert main(["pretrain-encoder", "--encoder", "resnet18", "--out", str(out), "--size", "32", "--steps", "1",
                 "--seed", "3"]) == 0
    printed = capsys.readouterr()
    assert printed.out.strip() == str(out) and "held-out accuracy" in printed.err
    assert read_standin_report(out)["settings"] == StandinSettings("resnet18", size=32, steps=1, seed=3).to_dict()


def test_cli_pretrain_encoder_default_is_the_cache(cache, fake_training, capsys):
    assert main(["pretrain-encoder", "--encoder", "resnet18"]) == 0
    assert capsys.readouterr().out.strip() == str(standin_path(StandinSettings("resnet18")))
    assert os.path.isfile(standin_path(StandinSettings("resnet18")))


def test_cli_pretrain_encoder_bad_input_exits_2(tmp_path, capsys):
    assert main(["pretrain-encoder", "--encoder", "resnet_nope", "--out", str(tmp_path / "w")]) == 2
    assert "Unknown encoder 'resnet_nope'" in capsys.readouterr().err
    assert main(["pretrain-encoder", "--encoder", "resnet18", "--steps", "0", "--out", str(tmp_path / "w")]) == 2
    assert "Invalid steps: 0" in capsys.readouterr().err


def test_cli_pretrain_encoder_out_a_folder_names_the_folder(tmp_path, capsys):
    """--out naming an existing folder was answered "Stand-in weights file not found"."""
    assert main(["pretrain-encoder", "--encoder", "resnet18", "--out", str(tmp_path), "--steps", "1"]) == 2
    error = capsys.readouterr().err
    assert f"{tmp_path} is a folder, not a weights file" in error and "resnet18-standin-" in error
