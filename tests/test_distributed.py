"""Runs over several processes (torch.distributed, gloo on the CPU, loopback only).

Reconstruct and train under 2 ranks are compared with one process: the same depth maps and the
same cloud; the same training step as one process with the doubled batch. A rank that fails
ends the run with a message naming the rank and the view, and ``--resume`` completes it.
"""
from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp

from ibmvs import distributed, ops
from ibmvs.distributed import RankFailedError, init_from_env, shard
from ibmvs.errors import InputError
from ibmvs.io.dense import read_dense_map
from ibmvs.io.ply import read_point_cloud
from ibmvs.model import IBMVS, ModelConfig, read_checkpoint, save_checkpoint
from ibmvs.reconstruct import ReconstructConfig, reconstruct
from ibmvs.train.config import TrainConfig
from ibmvs.train.loop import FINAL, METRICS, Trainer

TIMEOUT = 150  # seconds for one launched run (a hang fails the test instead of blocking it)
TORCHRUN_VARS = (*distributed.TORCHRUN_ENV, distributed.FAIL_ENV)
#: Fusion settings loose enough that random weights give points (the cloud must not be empty).
RECON_ARGS = ["--iters", "2", "--num-src", "2", "--max-size", "64", "--device", "cpu", "--backend", "torch",
              "--min-views", "1", "--reproj-error", "4", "--depth-error", "0.2", "--no-previews"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def child_env(**extra) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in TORCHRUN_VARS}
    env.update(OMP_NUM_THREADS="1", IBMVS_BACKEND="torch", **extra)
    return env


def torchrun(args: list[str], nproc: int = 2, **env) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", str(nproc), "--master-addr",
           "127.0.0.1", "--master-port", str(free_port()), "--monitor-interval", "0.2", "-m", "ibmvs_cli", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=TIMEOUT, env=child_env(**env))


@pytest.fixture(autouse=True)
def single_process(monkeypatch):
    """No torchrun variables in this process; pure-PyTorch ops; one thread (as the launched ranks)."""
    for k in TORCHRUN_VARS:
        monkeypatch.delenv(k, raising=False)
    previous, threads = ops.get_backend(), torch.get_num_threads()
    ops.set_backend("torch")
    torch.set_num_threads(1)
    yield
    ops.set_backend(previous)
    torch.set_num_threads(threads)


# ------------------------------------------------------------------------------------ pieces
def test_shard_is_contiguous_balanced_and_complete():
    for n in range(0, 10):
        items = [f"v{i}" for i in range(n)]
        for world in range(1, 5):
            parts = [shard(items, r, world) for r in range(world)]
            assert sum(parts, []) == items  # disjoint, complete, in order
            sizes = [len(p) for p in parts]
            assert max(sizes) - min(sizes) <= 1 and sizes == sorted(sizes, reverse=True)
            assert parts == [shard(items, r, world) for r in range(world)]  # deterministic
    assert shard(range(7), 1, 3) == [3, 4]
    with pytest.raises(ValueError):
        shard([1, 2], 2, 2)


def test_without_torchrun_the_context_is_a_single_process():
    ctx = init_from_env("cpu")
    assert (ctx.rank, ctx.world_size, ctx.backend, ctx.is_main, ctx.distributed) == (0, 1, None, True, False)
    assert ctx.device == torch.device("cpu")
    assert ctx.gather({"a": 1}) == [{"a": 1}] and ctx.shard([1, 2, 3]) == [1, 2, 3]
    assert ctx.any(True) and not ctx.any(False)
    ctx.barrier()
    with pytest.raises(ZeroDivisionError):  # a single process sees its own exceptions unchanged
        with ctx.guard("view x"):
            1 / 0


def test_missing_torchrun_variables_are_one_line_errors(monkeypatch):
    monkeypatch.setenv("RANK", "0")
    monkeypatch.setenv("WORLD_SIZE", "2")
    with pytest.raises(InputError, match="MASTER_ADDR, MASTER_PORT not set"):
        init_from_env("cpu")
    monkeypatch.setenv("RANK", "x")
    monkeypatch.setenv("MASTER_ADDR", "127.0.0.1")
    monkeypatch.setenv("MASTER_PORT", "1")
    with pytest.raises(InputError, match="RANK='x' is not an integer"):
        init_from_env("cpu")


# ------------------------------------------------------------------------------------ guard, train step
TINY = {"features": (8, 4, 2), "fpn_base_channels": 4}
LR = 1e-3


def tiny_samples(n: int, S: int, H: int = 32, W: int = 32) -> list[dict]:
    """Samples of random images over a fixed small rig, a GT depth of two planes with a hole."""
    from tests.test_train import tiny_sample

    return [tiny_sample(S, seed=i, H=H, W=W) for i in range(n)]


class ListDataset(torch.utils.data.Dataset):
    def __init__(self, samples):
        self.samples = samples

    def __len__(self):
        return len(self.samples)

    def set_epoch(self, epoch):
        pass

    def __getitem__(self, i):
        return self.samples[i]


def train_config(stage: int, batch: int) -> TrainConfig:
    # S of the samples = the stage's sources: no random source choice, so the step's draws do not
    # depend on the batch size (stage 3 draws its iteration t only)
    return TrainConfig.for_stage(stage, num_sources=1 if stage in (1, 2) else 2, iterations=2, lr=LR, batch_size=batch,
                                 max_steps=1, val_scenes=0, device="cpu", model=dict(TINY), seed=3)


def one_step(stage: int, batch: int, run_dir: Path) -> dict:
    """Gradients after, parameters after and log record of step 0 of a fresh Trainer."""
    S = 1 if stage in (1, 2) else 2
    trainer = Trainer(train_config(stage, batch), run_dir, progress=False, dataset=ListDataset(tiny_samples(2, S)),
                      log=lambda msg: None)
    rec = trainer.train_step(trainer.stream.batch(0), 0)
    grads = {n: p.grad.clone() for n, p in trainer.model.named_parameters() if p.grad is not None}
    params = {n: p.detach().clone() for n, p in trainer.model.named_parameters()}
    return {"rec": rec, "grads": grads, "params": params, "world": trainer.dist.world_size,
            "local_batch": trainer.stream.local_batch}


def _worker(rank: int, world: int, port: int, out_dir: str) -> None:
    """One rank of a spawned gloo group: guard semantics and a training step per stage."""
    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank), LOCAL_WORLD_SIZE=str(world),
                      MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(1)
    ops.set_backend("torch")
    out = Path(out_dir)
    result: dict = {}
    with distributed.session("cpu") as ctx:
        # 1. rank 1 fails: every rank raises the same message naming rank 1 and its step
        try:
            with ctx.guard(f"view v{rank}", record=out / f"rank{rank}.error", hint="rerun"):
                if rank == 1:
                    raise RuntimeError("boom\nsecond line")
        except RankFailedError as e:
            result["one"] = (str(e), e.quiet, e.failures)
        # 2. every rank fails the same way: said once, without rank prefixes
        try:
            with ctx.guard("input validation"):
                raise InputError("--images x: image folder not found")
        except RankFailedError as e:
            result["all"] = (str(e), e.quiet)
        result["gather"] = ctx.gather(rank * 10)
        for stage in (1, 2, 3):
            result[f"stage{stage}"] = one_step(stage, 2, out / f"run{stage}")
    torch.save(result, out / f"result{rank}.pt")


@pytest.fixture(scope="module")
def spawned(tmp_path_factory):
    out = tmp_path_factory.mktemp("spawned")
    env_backup = {k: os.environ.pop(k) for k in TORCHRUN_VARS if k in os.environ}
    try:
        ranks = mp.start_processes(_worker, args=(2, free_port(), str(out)), nprocs=2, start_method="spawn",
                                   join=False)
    finally:
        os.environ.update(env_backup)
    deadline = time.monotonic() + TIMEOUT
    while not ranks.join(timeout=1):  # (raises when a rank raised)
        if time.monotonic() > deadline:
            for proc in ranks.processes:
                proc.kill()
            pytest.fail(f"the spawned ranks did not finish within {TIMEOUT} s")
    return out, [torch.load(out / f"result{r}.pt", weights_only=False) for r in range(2)]


def test_a_failing_rank_fails_every_rank_with_its_name_and_step(spawned):
    out, results = spawned
    expected = ("rank 1 failed on view v1: RuntimeError: boom (traceback: "
                f"{out / 'rank1.error'}); rerun")
    for rank, res in enumerate(results):
        message, quiet, failures = res["one"]
        assert message == expected
        assert failures == [(1, "view v1", f"RuntimeError: boom (traceback: {out / 'rank1.error'})")]
        assert quiet is False  # printed by rank 0 and by the failed rank itself
    record = (out / "rank1.error").read_text()
    assert record.startswith("rank 1 of 2 failed on view v1") and "RuntimeError: boom" in record
    assert not (out / "rank0.error").exists()
    assert [r["all"] for r in results] == [("--images x: image folder not found", False),
                                           ("--images x: image folder not found", True)]
    assert [r["gather"] for r in results] == [[0, 10], [0, 10]]


@pytest.mark.parametrize("stage", [1, 2, 3])
def test_two_ranks_step_equals_one_process_with_the_doubled_batch(spawned, stage, tmp_path):
    _, results = spawned
    ref = one_step(stage, 2, tmp_path / "single")
    assert ref["world"] == 1 and ref["local_batch"] == 2
    for res in (r[f"stage{stage}"] for r in results):
        assert res["world"] == 2 and res["local_batch"] == 1
        assert res["grads"].keys() == ref["grads"].keys() and len(ref["grads"]) > 0
        for name, g in ref["grads"].items():
            torch.testing.assert_close(res["grads"][name], g, rtol=1e-4, atol=1e-7, msg=name)
        # Adam's first step is lr * g / (|g| + 1e-8): where g is rounding noise (~1e-11, e.g. the
        # W-Net's of a random network) it amplifies differences; a wrong batch would move ~lr
        for name, p in ref["params"].items():
            torch.testing.assert_close(res["params"][name], p, rtol=0, atol=0.02 * LR, msg=name)
        np.testing.assert_allclose(res["rec"]["loss"], ref["rec"]["loss"], rtol=1e-5)
        np.testing.assert_allclose(res["rec"]["levels"], ref["rec"]["levels"], rtol=1e-5)
        if stage == 2:
            np.testing.assert_allclose(res["rec"]["per_iteration"], ref["rec"]["per_iteration"], rtol=1e-5)
        elif stage == 3:
            assert res["rec"]["t"] == ref["rec"]["t"]
    # the ranks agree exactly with each other (DDP averaged the gradients)
    a, b = (r[f"stage{stage}"] for r in results)
    assert all(torch.equal(a["params"][n], b["params"][n]) for n in a["params"])


# ------------------------------------------------------------------------------------ reconstruct
@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """A 4-view 64x48 synthetic scene and seeded random weights of a tiny network."""
    from ibmvs.data.synthetic import SynthConfig, generate_scene, write_colmap_scene

    root = tmp_path_factory.mktemp("dist_scene")
    write_colmap_scene(generate_scene(SynthConfig(num_views=4, width=64, height=48, seed=1)), root / "scene")
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        save_checkpoint(root / "w.pt", IBMVS(ModelConfig(**TINY)))
    return root


def recon_args(scene: Path, out: Path) -> list[str]:
    return ["reconstruct", "--images", str(scene / "scene" / "images"),
            "--sparse", str(scene / "scene" / "sparse" / "0"), "--out", str(out), "--weights", str(scene / "w.pt"),
            *RECON_ARGS]


@pytest.fixture(scope="module")
def reference(scene):
    """The one-process run (in this process, without torchrun)."""
    out = scene / "single" / "cloud.ply"
    cfg = ReconstructConfig(images=scene / "scene" / "images", sparse=scene / "scene" / "sparse" / "0", out=out,
                            weights=scene / "w.pt", iters=2, num_src=2, max_size=64, device="cpu", backend="torch",
                            min_consistent_views=1, reproj_error=4.0, rel_depth_error=0.2, previews=False)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        summary = reconstruct(cfg, log=lambda msg: None, progress=False)
    finally:
        torch.set_num_threads(threads)
    assert summary["views_computed"] == 4 and summary["points"] > 100
    return out, summary


def assert_same_results(a: Path, b: Path, names: list[str]) -> None:
    """Identical per-view depth/confidence maps and the identical cloud (same points, same order)."""
    wa, wb = a.with_name(a.stem + "_workspace"), b.with_name(b.stem + "_workspace")
    for name in names:
        for sub in (f"depth_maps/{name}.photometric.bin", f"confidence_maps/{name}.bin",
                    f"depth_maps/{name}.geometric.bin"):
            np.testing.assert_array_equal(read_dense_map(wb / "stereo" / sub), read_dense_map(wa / "stereo" / sub), sub)
    ca, cb = read_point_cloud(a), read_point_cloud(b)
    assert ca.keys() == cb.keys()
    for k in ca:
        np.testing.assert_array_equal(cb[k], ca[k], k)


def test_two_ranks_reconstruct_the_same_depth_maps_and_cloud(scene, reference, tmp_path):
    ref_out, ref_summary = reference
    out = tmp_path / "cloud.ply"
    proc = torchrun(recon_args(scene, out) + ["--json"])
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads(proc.stdout)  # one JSON document: only rank 0 prints it
    assert summary["ranks"] == {"world_size": 2, "backend": "gloo", "views_per_rank": [2, 2]}
    assert summary["views_computed"] == 4 and summary["points"] == ref_summary["points"]
    assert sorted(summary["per_view_s"]) == sorted(ref_summary["per_view_s"])
    assert_same_results(ref_out, out, list(ref_summary["per_view_s"]))
    assert proc.stderr.count("points from 4 views") == 1  # rank 0 logs, rank 1 is quiet


def test_a_failing_rank_ends_the_run_and_resume_completes_it(scene, reference, tmp_path):
    ref_out, ref_summary = reference
    out = tmp_path / "cloud.ply"
    names = sorted(ref_summary["per_view_s"])
    # rank 1 holds views 2 and 3 (contiguous blocks) and fails on its first; rank 0 finishes view 0
    proc = torchrun(recon_args(scene, out), **{distributed.FAIL_ENV: names[2]})
    assert proc.returncode != 0
    errors = [line for line in proc.stderr.splitlines() if line.startswith("error: ")]
    assert errors and all(line == errors[0] for line in errors), proc.stderr[-3000:]
    assert errors[0].startswith(f"error: rank 1 failed on view {names[2]}: RuntimeError: injected failure")
    assert "rerun with --resume" in errors[0]
    state = out.with_name("cloud_workspace") / "stereo" / "ibmvs_state"
    assert "Traceback" in (state / "rank1.error").read_text()
    assert (state / f"{names[0]}.json").is_file() and not (state / f"{names[2]}.json").exists()
    assert not out.exists()

    proc = torchrun(recon_args(scene, out) + ["--resume", "--json"])
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads(proc.stdout)
    assert summary["views_resumed"] == 1 and summary["views_computed"] == 3
    assert summary["ranks"]["views_per_rank"] == [2, 1]
    assert not (state / "rank1.error").exists()
    assert_same_results(ref_out, out, names)


def test_one_rank_under_torchrun_names_the_view_and_a_plain_run_resumes(scene, reference, tmp_path):
    """One rank (the single-GPU torchrun case, here on gloo); the workspace is shared with plain runs."""
    ref_out, ref_summary = reference
    out = tmp_path / "cloud.ply"
    names = sorted(ref_summary["per_view_s"])
    proc = torchrun(recon_args(scene, out), nproc=1, **{distributed.FAIL_ENV: names[1]})
    assert proc.returncode != 0
    assert f"error: rank 0 failed on view {names[1]}: RuntimeError: injected failure" in proc.stderr
    proc = subprocess.run([sys.executable, "-m", "ibmvs_cli", *recon_args(scene, out), "--resume", "--json"],
                          capture_output=True, text=True, timeout=TIMEOUT, env=child_env())
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads(proc.stdout)
    assert summary["views_resumed"] == 1 and summary["ranks"] == {"world_size": 1, "backend": None,
                                                                  "views_per_rank": [3]}
    assert_same_results(ref_out, out, names)


# ------------------------------------------------------------------------------------ train command
def test_train_under_torchrun_writes_once_and_resumes(tmp_path):
    run = tmp_path / "run"
    args = ["train", "--stage", "2", "--out", str(run), "--steps", "2", "--batch", "2", "--size", "32x32",
            "--features", "8,4,2", "--iterations", "2", "--val-scenes", "0", "--ckpt-every", "1", "--log-every", "1",
            "--device", "cpu", "--no-progress", "--lr", str(LR)]
    proc = torchrun(args)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.count("stage 2: done at step 2/2") == 1
    proc = torchrun(args[:args.index("--steps") + 1] + ["3"] + args[args.index("--steps") + 2:] + ["--resume"])
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.count("stage 2: done at step 3/3") == 1
    assert proc.stderr.count("resuming stage 2") == 1
    lines = [json.loads(x) for x in (run / METRICS).read_text().splitlines()]
    assert [r["step"] for r in lines if r["type"] == "train"] == [1, 2, 3]  # rank 0 alone writes

    # the same 3 steps in one process with the whole batch
    cfg = TrainConfig.for_stage(2, max_steps=3, batch_size=2, width=32, height=32, model={"features": [8, 4, 2]},
                                iterations=2, val_scenes=0, checkpoint_every=1, log_every=1, device="cpu", lr=LR)
    Trainer(cfg, tmp_path / "single", progress=False, log=lambda msg: None).run()
    ref = read_checkpoint(tmp_path / "single" / FINAL)["state_dict"]
    got = read_checkpoint(run / FINAL)["state_dict"]
    assert ref.keys() == got.keys()
    for k in ref:
        torch.testing.assert_close(got[k], ref[k], rtol=0, atol=0.05 * LR, msg=k)  # (see the step test)
    ref_lines = [json.loads(x) for x in (tmp_path / "single" / METRICS).read_text().splitlines()]
    np.testing.assert_allclose([r["loss"] for r in lines if r["type"] == "train"],
                               [r["loss"] for r in ref_lines if r["type"] == "train"], rtol=1e-4)
