"""DepthNet on small timm encoders, local weights files, and the losses."""

import pytest
import torch

timm = pytest.importorskip("timm")

from depth_recipes.losses import DepthLoss, l2_loss, second_order_smoothness  # noqa: E402
from depth_recipes.models import DepthNet, disp_to_depth  # noqa: E402


@pytest.mark.parametrize("encoder", ["resnet18", "convnext_atto"])
@pytest.mark.parametrize("size", [(64, 96), (50, 70)])
def test_depth_at_input_resolution_within_range(encoder, size):
    net = DepthNet(encoder, min_depth=0.5, max_depth=8.0)
    depth = net(torch.rand(2, 3, *size))
    assert depth.shape == (2, 1, *size)
    assert bool((depth >= 0.5).all() and (depth <= 8.0).all())


def test_decoder_is_sized_from_feature_info():
    net = DepthNet("convnext_atto")  # 4 features at 1/4 … 1/32: still 5 blocks
    assert len(net.decoder.up) == 5
    assert net.decoder.skips == [2, 1, 0, None, None]
    assert net.decoder.fuse[0][0].in_channels == 256 + net.encoder.feature_info.channels()[2]
    resnet = DepthNet("resnet18")
    assert resnet.decoder.skips == [3, 2, 1, 0, None]


def test_normalisation_comes_from_the_encoder_config():
    net = DepthNet("resnet18")
    assert torch.allclose(net.mean.flatten(), torch.tensor([0.485, 0.456, 0.406]))


def test_disp_to_depth_spans_the_range():
    d = disp_to_depth(torch.tensor([0.0, 1.0]), 0.1, 10.0)
    torch.testing.assert_close(d, torch.tensor([10.0, 0.1]))


def test_local_weights_file_is_loaded_into_the_encoder(tmp_path):
    full = timm.create_model("resnet18")
    with torch.no_grad():
        full.conv1.weight.normal_()
    path = tmp_path / "resnet18.pth"
    torch.save(full.state_dict(), path)
    net = DepthNet("resnet18", pretrained_path=path)
    assert torch.equal(net.encoder.conv1.weight, full.conv1.weight)


def test_bad_weights_and_names_get_errors_naming_them(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.pth"):
        DepthNet("resnet18", pretrained_path=tmp_path / "missing.pth")
    bad = tmp_path / "truncated.pth"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="truncated.pth"):
        DepthNet("resnet18", pretrained_path=bad)
    with pytest.raises(ValueError, match="Unknown encoder 'resnet5O'.*resnet50"):
        DepthNet("resnet5O")


def test_losses():
    gt = torch.tensor([[[[1.0, 0.0], [2.0, float("nan")]]]])
    pred = torch.tensor([[[[2.0, 5.0], [2.0, 1.0]]]], requires_grad=True)
    loss = l2_loss(pred, gt)
    assert loss.item() == pytest.approx(0.5)
    loss.backward()
    assert pred.grad[0, 0, 0, 1] == 0 and torch.isfinite(pred.grad).all()
    plane = torch.linspace(1, 2, 8).repeat(1, 1, 8, 1)  # a plane in inverse depth is smooth
    assert second_order_smoothness(1 / plane).item() == pytest.approx(0.0, abs=1e-6)
    assert DepthLoss(0.001)(pred, gt, image=torch.rand(1, 3, 2, 2)).item() >= loss.item()


@pytest.mark.parametrize("depth", [0.3, 2.4, 9.5])
def test_init_depth_is_what_the_untrained_network_predicts(depth):
    from depth_recipes.models import depth_to_disp

    assert disp_to_depth(torch.tensor(depth_to_disp(depth, 0.1, 10.0)), 0.1, 10.0).item() == pytest.approx(depth)
    torch.manual_seed(0)
    net = DepthNet("test_resnet", init_depth=depth)
    with torch.no_grad():
        weights = net.decoder.head.weight.clone()
        net.decoder.head.weight.zero_()  # the bias alone sets the prediction
        assert net(torch.rand(2, 3, 32, 32)) == pytest.approx(torch.full((2, 1, 32, 32), depth), rel=1e-4)
    torch.manual_seed(0)
    assert torch.equal(DepthNet("test_resnet").decoder.head.weight, weights)  # weights keep their init


def test_init_depth_and_layer_scale_are_checked():
    with pytest.raises(ValueError, match="Invalid init_depth: 12"):
        DepthNet("test_resnet", init_depth=12.0)
    with pytest.raises(ValueError, match="no layer scale"):
        DepthNet("test_resnet", layer_scale_init=1.0)
    with pytest.raises(ValueError, match="Invalid layer_scale_init: 0"):
        DepthNet("convnext_atto", layer_scale_init=0.0)


def test_layer_scale_init_reaches_convnext_blocks():
    gammas = [p for name, p in DepthNet("convnext_atto", layer_scale_init=0.5).named_parameters() if "gamma" in name]
    assert gammas and all(torch.all(g == 0.5) for g in gammas)
    default = [p for name, p in DepthNet("convnext_atto").named_parameters() if "gamma" in name]
    assert all(torch.all(g == 1e-6) for g in default)  # timm's default: every block switched off
