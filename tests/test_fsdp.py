"""The wrappers over FSDP2 (``fully_shard``, 2 CPU ranks on gloo), and their distributed checkpoints.

Every wrapper's trajectory over a sharded model equals one process's over the unsharded model
on the ranks' concatenated batches (FSDP2 averages the gradients as DDP does); the meta weights
are DTensors sharded like their parameters, so each rank holds its shard only; and
torch.distributed.checkpoint saves and restores the whole wrapper (``get_optimizer_state_dict``,
``dcp.save`` / ``dcp.load``, ``set_optimizer_state_dict``), also onto one unsharded process.
"""

from __future__ import annotations

import functools

import torch
import torch.distributed as dist
import torch.distributed.checkpoint as dcp
from torch.distributed.checkpoint.state_dict import (
    get_model_state_dict,
    get_optimizer_state_dict,
    set_model_state_dict,
    set_optimizer_state_dict,
)

from reptile_opt import FirstOrderMAML, GradientAccumulation, ReptileOptimizer

from .helpers import wrapper_header
from .test_distributed import WORLD, spawn

STEPS, BATCH = 6, 3
KINDS = ("reptile", "accumulation", "fomaml")
INNERS = ("sgd", "adamw")


def model() -> torch.nn.Module:
    g = torch.Generator().manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.Tanh(), torch.nn.Linear(8, 2))
    with torch.no_grad():
        for p in net.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * 0.5)
    return net


def batches() -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Each step's batch of all ranks together; rank r trains on rows r·BATCH to (r + 1)·BATCH."""
    g = torch.Generator().manual_seed(1)
    return [(torch.randn(WORLD * BATCH, 4, generator=g), torch.randn(WORLD * BATCH, 2, generator=g))
            for _ in range(2 * STEPS)]


def build(kind: str, inner_name: str, net: torch.nn.Module):
    params = list(net.parameters())
    inner = (torch.optim.SGD(params, lr=0.1, momentum=0.9) if inner_name == "sgd"
             else torch.optim.AdamW(params, lr=0.02, weight_decay=0.1))
    scheduler = torch.optim.lr_scheduler.StepLR(inner, step_size=2, gamma=0.5)
    if kind == "reptile":
        opt = ReptileOptimizer(inner, 2, 0.5)
    elif kind == "accumulation":
        opt = GradientAccumulation(inner, 2)
    else:
        opt = FirstOrderMAML(inner, 2, meta_optimizer=functools.partial(torch.optim.SGD, lr=0.05))
    return opt, scheduler


def train(net, opt, scheduler, steps, rank=None):
    for x, y in steps:
        if rank is not None:
            x, y = x[rank * BATCH:(rank + 1) * BATCH], y[rank * BATCH:(rank + 1) * BATCH]
        opt.zero_grad()
        torch.nn.functional.mse_loss(net(x), y).backward()
        opt.step()
        scheduler.step()


def shard(net: torch.nn.Module) -> torch.nn.Module:
    from torch.distributed.device_mesh import init_device_mesh
    from torch.distributed.fsdp import fully_shard

    mesh = init_device_mesh("cpu", (WORLD,))
    for layer in net:
        if isinstance(layer, torch.nn.Linear):
            fully_shard(layer, mesh=mesh)
    return fully_shard(net, mesh=mesh)


def full(tensors) -> list[torch.Tensor]:
    from torch.distributed.tensor import DTensor

    return [t.full_tensor() if isinstance(t, DTensor) else t.detach().clone() for t in tensors]


def local_bytes(tensors) -> int:
    from torch.distributed.tensor import DTensor

    return sum((t.to_local() if isinstance(t, DTensor) else t).nbytes for t in tensors)


def trajectory_worker(rank, out_dir):
    out = {}
    net = shard(model())
    try:  # local mode over sharded parameters: refused when the optimizer is built
        ReptileOptimizer(torch.optim.SGD(net.parameters(), lr=0.1), 2, process_group=dist.group.WORLD)
    except ValueError as error:
        out["local_mode"] = str(error)
    for kind in KINDS:
        for inner_name in INNERS:
            net = shard(model())
            opt, scheduler = build(kind, inner_name, net)
            train(net, opt, scheduler, batches()[:STEPS], rank)
            entry = {"params": full(net.parameters())}
            if kind == "reptile":
                from torch.distributed.tensor import DTensor

                meta = list(opt.meta_parameters())
                entry["meta_dtensors"] = all(isinstance(m, DTensor) for m in meta)
                entry["placements"] = all(m.placements == p.placements
                                          for m, p in zip(meta, net.parameters(), strict=True))
                entry["meta_bytes"] = local_bytes(meta)
            out[(kind, inner_name)] = entry
    torch.save(out, f"{out_dir}/trajectory{rank}.pt")


def test_every_wrapper_over_fsdp2_follows_the_unsharded_trajectory(tmp_path):
    spawn(trajectory_worker, tmp_path)
    ranks = [torch.load(tmp_path / f"trajectory{r}.pt") for r in range(WORLD)]
    assert all("local mode over sharded (FSDP2 / DTensor) parameters is not supported" in out.get("local_mode", "")
               for out in ranks)
    worst = 0.0
    for kind in KINDS:
        for inner_name in INNERS:
            net = model()
            opt, scheduler = build(kind, inner_name, net)
            train(net, opt, scheduler, batches()[:STEPS])
            for out in ranks:
                for sharded, plain in zip(out[(kind, inner_name)]["params"], net.parameters(), strict=True):
                    worst = max(worst, float((sharded - plain).abs().max()))
            if kind == "reptile":
                unsharded_bytes = sum(m.nbytes for m in opt.meta_parameters())
                for out in ranks:
                    entry = out[(kind, inner_name)]
                    assert entry["meta_dtensors"] and entry["placements"]
                    # each rank holds its shard of the meta weights: about 1/WORLD of them
                    assert entry["meta_bytes"] < 0.6 * unsharded_bytes
    print(f"largest difference from the unsharded run: {worst:.1e}")
    assert worst <= 1e-6, worst


# ---- distributed checkpoints -----------------------------------------------------------------

def dcp_worker(rank, out_dir):
    """Train 3 steps (mid-meta-iteration), save with DCP, train on; a fresh model and optimizer
    loaded from the checkpoint go on to the same weights, bit for bit."""
    steps = batches()
    for kind in KINDS:
        net = shard(model())
        opt, scheduler = build(kind, "adamw", net)
        train(net, opt, scheduler, steps[:3], rank)
        state = {"model": get_model_state_dict(net), "optim": get_optimizer_state_dict(net, opt)}
        dcp.save(state, checkpoint_id=f"{out_dir}/{kind}")
        counters = wrapper_header(opt.state_dict())
        train(net, opt, scheduler, steps[3:STEPS], rank)
        straight = full(net.parameters())

        fresh = shard(torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.Tanh(), torch.nn.Linear(8, 2)))
        fresh_opt, fresh_scheduler = build(kind, "adamw", fresh)
        state = {"model": get_model_state_dict(fresh), "optim": get_optimizer_state_dict(fresh, fresh_opt)}
        dcp.load(state, checkpoint_id=f"{out_dir}/{kind}")
        set_model_state_dict(fresh, state["model"])
        set_optimizer_state_dict(fresh, fresh_opt, state["optim"])
        fresh_scheduler.load_state_dict(scheduler.state_dict() | {"last_epoch": 3, "_step_count": 4})
        for group in fresh_opt.param_groups:  # the schedule's lr at step 3, as the checkpoint holds it
            group["lr"] = scheduler.base_lrs[0] * 0.5 ** (3 // 2)
        restored = wrapper_header(fresh_opt.state_dict())
        train(fresh, fresh_opt, fresh_scheduler, steps[3:STEPS], rank)
        resumed = full(fresh.parameters())
        torch.save({"straight": straight, "resumed": resumed, "counters": (counters, restored)},
                   f"{out_dir}/dcp-{kind}-{rank}.pt")


def test_dcp_saves_and_restores_every_wrapper_mid_iteration(tmp_path):
    spawn(dcp_worker, tmp_path)
    for kind in KINDS:
        for rank in range(WORLD):
            out = torch.load(tmp_path / f"dcp-{kind}-{rank}.pt")
            saved, restored = out["counters"]
            assert {k: v for k, v in saved.items() if k != "buffers"} == \
                {k: v for k, v in restored.items() if k != "buffers"}, kind
            assert all(torch.equal(a, b) for a, b in zip(out["straight"], out["resumed"], strict=True)), kind

        # Resharding: the 2-rank checkpoint loads into one process's unsharded model and optimizer.
        net = model()
        opt, _ = build(kind, "adamw", net)
        state = {"model": get_model_state_dict(net), "optim": get_optimizer_state_dict(net, opt)}
        dcp.load(state, checkpoint_id=str(tmp_path / kind), no_dist=True)
        set_model_state_dict(net, state["model"])
        set_optimizer_state_dict(net, opt, state["optim"])
        reference = model()
        reference_opt, reference_scheduler = build(kind, "adamw", reference)
        train(reference, reference_opt, reference_scheduler, batches()[:3])
        assert wrapper_header(opt.state_dict())["skipped_steps"] == 0
        for a, b in zip(net.parameters(), reference.parameters(), strict=True):
            torch.testing.assert_close(a, b, rtol=0, atol=1e-6)
        if kind == "reptile":
            for a, b in zip(opt.meta_parameters(), reference_opt.meta_parameters(), strict=True):
                torch.testing.assert_close(a, b, rtol=0, atol=1e-6)
