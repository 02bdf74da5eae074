"""The DPT head over timm ViTs (``model.decoder=dpt``): shapes and range at several sizes and
patches, gradients to every block, state-dict round trips, local ViT weights, a few training
steps, and a tiny meta_init run through the CLI that resumes bit-identical after SIGKILL."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import timm
import torch
from safetensors.torch import load_file, save_file

from depth_recipes.cli import main
from depth_recipes.dpt import DPTDepthNet, dpt_blocks
from depth_recipes.models import disp_to_depth
from depth_recipes.recipes import ConfigError, create_recipe
from depth_recipes.training import RunFolder, build_model, load_weights

from .test_own_model import cli_args, kill_and_rerun
from .tiny import TINY

ROOT = Path(__file__).resolve().parents[1]
SMALL = {"depth": 2, "embed_dim": 64, "num_heads": 2}  # a ViT-S/16 cut down to CPU-test size
DPT = {"model.encoder": "test_vit", "model.decoder": "dpt"}


def tiny_vit(encoder="vit_small_patch16_224", size=(32, 32), **kwargs) -> DPTDepthNet:
    torch.manual_seed(0)
    args = {} if encoder.startswith("test_") else SMALL
    return DPTDepthNet(encoder, img_size=size, encoder_args=args, **kwargs)


@pytest.mark.parametrize("encoder, size, other", [
    ("test_vit", (32, 32), (48, 64)),
    ("vit_small_patch16_224", (64, 64), (32, 96)),
    ("vit_small_patch14_dinov2", (28, 42), (56, 56)),  # patch 14: 1/3.5 … 1/28 grids, resized to the input
    ("vit_small_patch8_224", (32, 32), (40, 24)),
])
def test_depth_in_range_at_several_sizes(encoder, size, other):
    model = tiny_vit(encoder, size, min_depth=0.2, max_depth=8.0).eval()
    with torch.no_grad():
        for h, w in (size, other):  # other: dynamic_img_size resamples the position embedding
            depth = model(torch.rand(2, 3, h, w))
            assert depth.shape == (2, 1, h, w)
            assert bool(torch.isfinite(depth).all()) and bool(((depth >= 0.2) & (depth <= 8.0)).all())


def test_the_hybrid_vit_takes_the_head():
    model = DPTDepthNet("vit_small_r26_s32_224", img_size=(64, 64), encoder_args={"depth": 2}).eval()
    assert model.patch == (32, 32)  # the ResNet stem's 1/32 grid: ×8, ×4, ×2, ×1
    with torch.no_grad():
        assert model(torch.rand(1, 3, 64, 96)).shape == (1, 1, 64, 96)


def test_dpt_taps_evenly_spread_blocks():
    assert dpt_blocks(12) == [2, 5, 8, 11] and dpt_blocks(24) == [5, 11, 17, 23] and dpt_blocks(2) == [0, 0, 1, 1]


def test_bad_inputs_are_one_line_errors():
    model = tiny_vit()
    with pytest.raises(ValueError, match="divisible by its patch 16×16, got 40×32"):
        model(torch.rand(1, 3, 40, 32))
    with pytest.raises(ValueError, match="needs a timm ViT|cannot build 'test_resnet'"):
        DPTDepthNet("test_resnet")
    with pytest.raises(ValueError, match="no class token to project"):
        DPTDepthNet("vit_small_patch16_224", img_size=(32, 32), readout="project",
                    encoder_args={**SMALL, "class_token": False, "global_pool": "avg"})
    with pytest.raises(ValueError, match="Invalid readout: 'add'"):
        tiny_vit(readout="add")
    with pytest.raises(ValueError, match="Invalid init_depth"):
        tiny_vit(init_depth=20.0)


@pytest.mark.parametrize("readout", ["project", "ignore"])
def test_gradients_reach_every_block(readout):
    model = tiny_vit("test_vit", readout=readout)
    model(torch.rand(2, 3, 32, 32)).log().mean().backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not bool(p.grad.abs().sum() > 0)]
    assert not missing
    assert model.readout == readout and (model.reassemble[0].readout is not None) == (readout == "project")


def test_init_depth_sets_the_head_like_depthnets():
    model = tiny_vit(init_depth=3.0, min_depth=0.1, max_depth=10.0)
    bias = model.head[-1].bias.detach()
    assert float(disp_to_depth(torch.sigmoid(bias), 0.1, 10.0)) == pytest.approx(3.0, rel=1e-5)


def test_a_state_dict_round_trip(tmp_path):
    source, target = tiny_vit("test_vit"), DPTDepthNet("test_vit", img_size=(32, 32))
    image = torch.rand(2, 3, 32, 32)
    save_file({k: v.contiguous() for k, v in source.state_dict().items()}, tmp_path / "model.safetensors")
    load_weights(target, tmp_path / "model.safetensors")
    source.eval(), target.eval()
    assert torch.equal(source(image), target(image))
    assert "encoder.norm.weight" not in source.state_dict()  # pruned after the last tapped block: all trained


@pytest.mark.parametrize("suffix", [".pt", ".safetensors"])
def test_pretrained_path_loads_local_vit_weights(tmp_path, suffix):
    """A full timm ViT's weights (classifier, 224² position embedding) written here, loaded
    through timm: the head dropped, the position embedding resampled to img_size."""
    torch.manual_seed(1)
    vit = timm.create_model("vit_small_patch16_224", num_classes=10, **SMALL)
    path = tmp_path / f"vit{suffix}"
    state = {k: v.contiguous() for k, v in vit.state_dict().items()}
    torch.save(state, path) if suffix == ".pt" else save_file(state, path)
    model = DPTDepthNet("vit_small_patch16_224", img_size=(32, 48), pretrained_path=path, encoder_args=SMALL)
    loaded = model.encoder.state_dict()
    assert torch.equal(loaded["blocks.1.mlp.fc2.weight"], state["blocks.1.mlp.fc2.weight"])
    assert loaded["pos_embed"].shape == (1, 1 + 2 * 3, 64)  # 14 × 14 resampled to 2 × 3 (+ the class token)
    with pytest.raises(ValueError, match="Could not load encoder weights"):
        DPTDepthNet("vit_small_patch16_224", pretrained_path=path, encoder_args={**SMALL, "embed_dim": 32})


def test_layer_scale_init_is_timms_init_values():
    model = tiny_vit(layer_scale_init=0.5)
    assert torch.equal(model.encoder.blocks[0].ls1.gamma.detach(), torch.full((64,), 0.5))


def test_a_few_training_steps_lower_the_loss():
    model = tiny_vit("test_vit", init_depth=2.0)
    torch.manual_seed(0)
    image = torch.rand(4, 3, 32, 32)
    target = 1 + 3 * image.mean(1, keepdim=True)  # depth a function of the image
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3)
    losses = []
    for _ in range(15):
        optimizer.zero_grad()
        loss = (model(image) - target).square().mean()
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.7 * losses[0]


def test_the_config_builds_dpt_and_checks_its_keys():
    config = create_recipe("meta_init", overrides={**TINY, **DPT, "model.encoder_args": {"depth": 2}}).config
    model = build_model(config, init_depth=2.0)
    assert isinstance(model, DPTDepthNet) and len(model.encoder.blocks) == 2
    assert model.encoder.patch_embed.grid_size == (2, 2)  # img_size = data.size
    with pytest.raises(ConfigError, match=r"Invalid model.decoder: 'dtp' \(valid: monodepth2, dpt\)"):
        create_recipe("meta_init", overrides={**TINY, "model.decoder": "dtp"})
    with pytest.raises(ConfigError, match="key 'depthh': test_vit .* takes no such argument; did you mean 'depth'"):
        create_recipe("meta_init", overrides={**TINY, **DPT, "model.encoder_args": {"depthh": 2}})


def test_a_cnn_with_dpt_or_a_bad_size_is_one_line(tmp_path, capsys):
    args = [f"{k}={json.dumps(v)}" for k, v in {**TINY, "model.decoder": "dpt"}.items()]
    assert main(["run", "supervised", "--out", str(tmp_path / "cnn"), *args]) == 2
    assert "model: model.decoder=dpt cannot build 'test_resnet'" in capsys.readouterr().err
    args = [f"{k}={json.dumps(v)}" for k, v in {**TINY, **DPT, "data.size": [32, 40]}.items()]
    assert main(["run", "supervised", "--out", str(tmp_path / "size"), *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "model.encoder=test_vit (model.decoder=dpt) cannot take data.size=[32, 40]" in err[0]


@pytest.mark.slow
def test_a_dpt_meta_init_run_evaluates_and_resumes_bit_identical_after_sigkill(tmp_path, capsys):
    reference, killed = kill_and_rerun(tmp_path, cli_args({**TINY, **DPT, "checkpoint_every": 2}))
    first, second = load_file(reference / "model.safetensors"), load_file(killed / "model.safetensors")
    assert first.keys() == second.keys() and all(torch.equal(first[k], second[k]) for k in first)
    assert RunFolder(killed).read_metrics() == RunFolder(reference).read_metrics()
    assert RunFolder(killed).read_results() == RunFolder(reference).read_results()
    capsys.readouterr()  # what the reference run printed
    assert main(["eval", str(killed), "--data", "synthetic/va", "--json"]) == 0
    scored = json.loads(capsys.readouterr().out)["synthetic/va"]
    assert scored["abs_rel"] == pytest.approx(RunFolder(reference).read_results()["synthetic/va"]["abs_rel"])
