"""ReptileOptimizer on torch.distributed (gloo, 2 CPU processes), in both modes.

Synced mode (``process_group=None`` under DDP): DDP averages the gradients of the ranks' equal
batches, so every rank takes the same inner steps and meta steps as one process on the
concatenated batch: ranks stay bit-identical and match that single-process run.

Local mode (``process_group=dist.group.WORLD``, a plain model): each rank explores its own
tasks, and the meta step is taken on the mean of the ranks' θᴸ.
"""

import contextlib
import gc

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from torch.utils.data import DataLoader, DistributedSampler, TensorDataset

import reptile_opt
from reptile_opt import FineGrainedTasks, ReptileOptimizer
from reptile_opt.distributed import SYNCED, check_process_group
from reptile_opt.functional import reptile_update

pytestmark = pytest.mark.xdist_group("distributed")  # its module fixture is built once: one worker runs it

WORLD, STEPS, BATCH = 2, 3, 2


def data():
    g = torch.Generator().manual_seed(0)
    return TensorDataset(torch.randn(12, 3, generator=g), torch.randn(12, 1, generator=g))


def model():
    torch.manual_seed(0)
    return torch.nn.Sequential(torch.nn.Linear(3, 5), torch.nn.Tanh(), torch.nn.Linear(5, 1))


def in_process_group(rank, run, init_file, out_dir):
    """``run(rank, out_dir)`` on a gloo group, destroyed only once nothing holds the group.

    DDP and a local-mode ReptileOptimizer keep a reference to their process group. Were one
    still alive at exit, gloo's threads would be torn down during interpreter finalisation, which
    now and then aborts the process ("terminate called without an active exception", SIGABRT).
    So ``run`` returns (its objects die with its frame), the garbage is collected, and the ranks
    meet at a barrier before the group is destroyed.
    """
    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=WORLD)
    try:
        run(rank, out_dir)
        gc.collect()
        dist.barrier()
    finally:
        dist.destroy_process_group()


def spawn(run, out_dir):
    """``run`` on WORLD processes, each a rank of one gloo group."""
    mp.spawn(in_process_group, args=(run, str(out_dir / "init"), str(out_dir)), nprocs=WORLD, join=True)


def worker(rank, out_dir):
    net = torch.nn.parallel.DistributedDataParallel(model())
    opt = ReptileOptimizer(torch.optim.SGD(net.parameters(), lr=0.1), STEPS, meta_lr=0.5)
    sampler = DistributedSampler(data(), num_replicas=WORLD, rank=rank, shuffle=False)
    for x, y in FineGrainedTasks(DataLoader(data(), batch_size=BATCH, sampler=sampler), STEPS):
        opt.zero_grad()
        torch.nn.functional.mse_loss(net(x), y).backward()
        opt.step()
    torch.save([p.detach() for p in net.module.parameters()], f"{out_dir}/rank{rank}.pt")


def test_ranks_stay_in_sync_and_match_one_process(tmp_path):
    spawn(worker, tmp_path)
    ranks = [torch.load(tmp_path / f"rank{r}.pt", weights_only=True) for r in range(WORLD)]
    for a, b in zip(*ranks, strict=True):
        assert torch.equal(a, b)

    single = model()
    opt = ReptileOptimizer(torch.optim.SGD(single.parameters(), lr=0.1), STEPS, meta_lr=0.5)
    x, y = data().tensors
    per_rank = [torch.arange(r, len(x), WORLD) for r in range(WORLD)]  # DistributedSampler's order
    batches = [torch.cat([idx[i:i + BATCH] for idx in per_rank]) for i in range(0, len(per_rank[0]), BATCH)]
    for index in FineGrainedTasks(batches, STEPS):
        opt.zero_grad()
        torch.nn.functional.mse_loss(single(x[index]), y[index]).backward()
        opt.step()
    assert opt.meta_step_count == 3
    for a, b in zip(ranks[0], single.parameters(), strict=True):
        torch.testing.assert_close(a, b.detach(), rtol=1e-6, atol=1e-7)


# --- local mode (process_group=...) and checkpoints in both modes ------------------------------
#
# One spawn runs every phase on both ranks (process start-up is most of the cost); the tests
# below read what the ranks wrote.

LOCAL_ITERATIONS = 3


def local_batches(rank):
    """Rank ``rank``'s own tasks: one (x, y) batch per meta-iteration, its DistributedSampler shard."""
    x, y = data().tensors
    index = torch.arange(rank, len(x), WORLD)
    return [(x[index[i:i + BATCH]], y[index[i:i + BATCH]]) for i in range(0, len(index), BATCH)]


def run_steps(net, opt, batches, start, stop, poison=()):
    """Inner steps ``start`` to ``stop`` of the run; step s uses meta-iteration s // STEPS's batch."""
    for s in range(start, stop):
        x, y = batches[s // STEPS]
        opt.zero_grad()
        loss = torch.nn.functional.mse_loss(net(x), y)
        loss.backward()
        if s in poison:
            next(net.parameters()).grad.fill_(float("nan"))
        opt.step()


def local_opt(net, **kwargs):
    return ReptileOptimizer(torch.optim.SGD(net.parameters(), lr=0.1), STEPS, meta_lr=0.5,
                            process_group=dist.group.WORLD, **kwargs)


def checkpoint_round_trip(make, batches, path):
    """Run all steps, saving in the middle of meta-iteration 2; then resume from there afresh."""
    total, cut = LOCAL_ITERATIONS * STEPS, STEPS + 1
    net, opt = make()
    run_steps(net, opt, batches, 0, cut)
    torch.save({"model": net.state_dict(), "opt": opt.state_dict()}, path)
    run_steps(net, opt, batches, cut, total)
    net2, opt2 = make()
    saved = torch.load(path, weights_only=True)
    net2.load_state_dict(saved["model"])
    opt2.load_state_dict(saved["opt"])
    run_steps(net2, opt2, batches, cut, total)
    return [p.detach() for p in net.parameters()], [p.detach() for p in net2.parameters()]


def all_phases(rank, out_dir):
    batches, out = local_batches(rank), {}

    net = model()
    opt = local_opt(net)
    calls, all_reduce = [], dist.all_reduce
    dist.all_reduce = lambda tensor, *a, **k: calls.append(tensor.numel()) or all_reduce(tensor, *a, **k)
    try:
        run_steps(net, opt, batches, 0, LOCAL_ITERATIONS * STEPS)
    finally:
        dist.all_reduce = all_reduce
    out["local"] = [p.detach() for p in net.parameters()]
    out["local_meta_steps"] = opt.meta_step_count
    out["local_all_reduces"] = calls

    def local_adam():
        net = model()
        return net, ReptileOptimizer(torch.optim.Adam(net.parameters(), lr=0.01), STEPS, meta_lr=0.5,
                                     process_group=dist.group.WORLD)
    out["local_resume"] = checkpoint_round_trip(local_adam, batches, f"{out_dir}/local{rank}.pt")

    def synced_adam():
        net = torch.nn.parallel.DistributedDataParallel(model())
        return net, ReptileOptimizer(torch.optim.Adam(net.parameters(), lr=0.01), STEPS, meta_lr=0.5)
    out["synced_resume"] = checkpoint_round_trip(synced_adam, batches, f"{out_dir}/synced{rank}.pt")

    # A NaN gradient on rank 1 only, in meta-iteration 2: both ranks skip it, and stay equal.
    net = model()
    opt = local_opt(net, on_nonfinite="skip")
    run_steps(net, opt, batches, 0, LOCAL_ITERATIONS * STEPS, poison={STEPS + 1} if rank == 1 else ())
    out["skip"] = ([p.detach() for p in net.parameters()], opt.skipped_steps, opt.meta_step_count)

    # A NaN closure loss on rank 0 only: both ranks raise, with the model on the meta weights.
    net = model()
    opt = local_opt(net)
    x, y = batches[0]

    def closure():
        opt.zero_grad()
        loss = torch.nn.functional.mse_loss(net(x), y)
        loss.backward()
        return loss * float("nan") if rank == 0 else loss

    raised = False
    try:
        for _ in range(STEPS):
            opt.step(closure)
    except reptile_opt.NonFiniteError:
        raised = True
    out["loss_raise"] = (raised, all(torch.equal(p, s) for p, s in
                                     zip(net.parameters(), opt.meta_parameters(), strict=True)))
    torch.save(out, f"{out_dir}/phases{rank}.pt")


@pytest.fixture(scope="module")
def phases(tmp_path_factory):
    out = tmp_path_factory.mktemp("phases")
    spawn(all_phases, out)
    return [torch.load(out / f"phases{r}.pt", weights_only=True) for r in range(WORLD)]


def test_local_mode_ranks_end_identical(phases):
    assert phases[0]["local_meta_steps"] == LOCAL_ITERATIONS
    # one all-reduce per meta-iteration: every weight, and the loss flag
    n_weights = sum(p.numel() for p in model().parameters())
    assert phases[0]["local_all_reduces"] == [n_weights + 1] * LOCAL_ITERATIONS
    for a, b in zip(phases[0]["local"], phases[1]["local"], strict=True):
        assert torch.equal(a, b)


def test_local_mode_is_the_meta_step_on_the_mean_of_the_ranks_explorations(phases):
    meta = [p.detach().clone() for p in model().parameters()]
    per_rank = [local_batches(r) for r in range(WORLD)]
    for it in range(LOCAL_ITERATIONS):
        explored = []
        for batches in per_rank:
            net = model()
            with torch.no_grad():
                for p, m in zip(net.parameters(), meta, strict=True):
                    p.copy_(m)
            sgd = torch.optim.SGD(net.parameters(), lr=0.1)
            run_steps(net, sgd, batches, it * STEPS, (it + 1) * STEPS)
            explored.append([p.detach() for p in net.parameters()])
        mean = [sum(ts) / WORLD for ts in zip(*explored, strict=True)]
        reptile_update(meta, mean, 0.5)
    for a, b in zip(phases[0]["local"], meta, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-7)
    # (and training moved the weights: the comparison is not between two initialisations)
    assert not all(torch.allclose(a, b) for a, b in zip(phases[0]["local"], model().parameters(), strict=True))


@pytest.mark.parametrize("mode", ["local", "synced"])
def test_state_dict_resumes_bit_exactly_mid_iteration(phases, mode):
    for rank in range(WORLD):
        uninterrupted, resumed = phases[rank][f"{mode}_resume"]
        assert all(torch.equal(a, b) for a, b in zip(uninterrupted, resumed, strict=True))
    for a, b in zip(phases[0][f"{mode}_resume"][0], phases[1][f"{mode}_resume"][0], strict=True):
        assert torch.equal(a, b)


def test_local_mode_ranks_skip_and_raise_together(phases):
    (w0, skipped0, taken0), (w1, skipped1, taken1) = phases[0]["skip"], phases[1]["skip"]
    assert (skipped0, taken0) == (skipped1, taken1) == (1, LOCAL_ITERATIONS - 1)
    assert all(torch.equal(a, b) for a, b in zip(w0, w1, strict=True))
    assert phases[0]["loss_raise"] == phases[1]["loss_raise"] == (True, True)


def test_process_group_is_checked_before_anything_changes():
    net = model()
    with pytest.raises(TypeError, match="Invalid process_group: 'world'"):
        ReptileOptimizer(torch.optim.SGD(net.parameters(), lr=0.1), 2, process_group="world")


def test_local_mode_asked_before_init_process_group_is_refused_with_nothing_changed():
    assert not dist.is_initialized()
    net = model()
    inner = torch.optim.SGD(net.parameters(), lr=0.1)
    with pytest.raises(ValueError, match=r"Invalid process_group: None, which is what torch\.distributed\.group\.WORLD "
                                         r"is before init_process_group.*call torch\.distributed\.init_process_group"):
        ReptileOptimizer(inner, 2, process_group=dist.group.WORLD)
    assert not inner.state
    assert ReptileOptimizer(inner, 2).process_group is None  # left out: synced mode


def test_a_wrapper_given_none_once_init_process_group_has_run_is_in_synced_mode(tmp_path):
    dist.init_process_group("gloo", init_method=f"file://{tmp_path / 'init'}", rank=0, world_size=1)
    try:
        inner = torch.optim.SGD(model().parameters(), lr=0.1)
        assert ReptileOptimizer(inner, 2, process_group=None).process_group is None
        assert ReptileOptimizer(inner, 2, process_group=dist.group.WORLD).process_group is dist.group.WORLD
    finally:
        dist.destroy_process_group()


def test_world_before_init_process_group_is_refused_naming_the_mistake():
    assert not dist.is_initialized()
    assert check_process_group(SYNCED) is None  # the default: synced mode
    with pytest.raises(ValueError, match=r"Invalid process_group: None, which is what "
                                         r"torch\.distributed\.group\.WORLD is before init_process_group"):
        check_process_group(dist.group.WORLD)


def test_none_once_init_process_group_has_run_is_synced_mode(tmp_path):
    dist.init_process_group("gloo", init_method=f"file://{tmp_path / 'init'}", rank=0, world_size=1)
    try:
        assert check_process_group(None) is None
        assert check_process_group(dist.group.WORLD) is dist.group.WORLD
    finally:
        dist.destroy_process_group()


# --- GradientAccumulation under DDP: one all-reduce per window ---------------------------------

ACCUMULATION, MICRO_STEPS = 3, 6


def accumulation_worker(rank, out_dir):
    from torch.distributed.algorithms.ddp_comm_hooks.default_hooks import allreduce_hook

    g = torch.Generator().manual_seed(100 + rank)  # each rank its own micro-batches
    batches = [(torch.randn(BATCH, 3, generator=g), torch.randn(BATCH, 1, generator=g)) for _ in range(MICRO_STEPS)]
    out = {}
    for variant in ("every_micro_step", "accumulate"):
        net = torch.nn.parallel.DistributedDataParallel(model())
        calls = []

        def counting_hook(state, bucket, calls=calls):
            calls.append(bucket.buffer().numel())
            return allreduce_hook(state, bucket)

        net.register_comm_hook(None, counting_hook)
        opt = reptile_opt.GradientAccumulation(torch.optim.SGD(net.parameters(), lr=0.1, momentum=0.9), ACCUMULATION)
        for x, y in batches:
            opt.zero_grad()
            context = opt.accumulate(net) if variant == "accumulate" else contextlib.nullcontext()
            with context:
                torch.nn.functional.mse_loss(net(x), y).backward()
            opt.step()
        out[variant] = ([p.detach().clone() for p in net.module.parameters()], len(calls), sum(calls))
    torch.save(out, f"{out_dir}/accumulation{rank}.pt")


def test_accumulation_under_ddp_syncs_once_per_window_to_the_same_trajectory(tmp_path):
    spawn(accumulation_worker, tmp_path)
    ranks = [torch.load(tmp_path / f"accumulation{r}.pt") for r in range(WORLD)]
    for out in ranks:
        every, once = out["every_micro_step"], out["accumulate"]
        assert every[1] == MICRO_STEPS and once[1] == MICRO_STEPS // ACCUMULATION  # all-reduces (one bucket each)
        assert once[2] == every[2] // ACCUMULATION  # elements sent: a third
        for a, b in zip(every[0], once[0], strict=True):  # the sum of the means is the mean of the sums
            torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-7)
    for a, b in zip(ranks[0]["accumulate"][0], ranks[1]["accumulate"][0], strict=True):
        assert torch.equal(a, b)  # the ranks stay identical
