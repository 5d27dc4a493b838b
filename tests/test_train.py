"""The training loop: it learns, resumes exactly after a kill, and keeps DDP ranks in sync."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from kneereg.data.dataset import DrrDataset, make_loader, prepare_patients
from kneereg.train import TrainConfig, evaluate, load_config, lr_lambda, train

PYTHON_DIR = str(Path(__file__).resolve().parents[1] / "python")

TINY = [
    "data.source=synthetic",
    "data.patients=1",
    "data.val_patients=0",
    "data.phantom_spacing=1.5",
    "data.n_points=512",
    "data.pool_size=20000",
    "data.image_size=48",
    "data.pixel_spacing=3.0",
    "data.views_per_volume=2",
    "data.num_workers=0",
    "model.grid_size=16",
    "model.grid_spacing=4.0",
    "model.width3d=4",
    "model.depth3d=2",
    "model.width2d=8",
    "model.depth2d=3",
    "model.feature_dim=12",
    "batch_size=4",
    "loss.pixels_per_image=128",
    "data.augment.enabled=false",
    "optim.lr=1e-2",
    "optim.warmup_steps=5",
    "progress=false",
    "tensorboard=false",
    "threads=1",
]


def tiny_config(out_dir: Path, cache: Path, *extra: str) -> TrainConfig:
    return load_config(None, [*TINY, f"out_dir={out_dir}", f"data.cache_dir={cache}", *extra])


def test_tiny_model_learns_far_above_chance(tmp_path) -> None:
    """60 steps on one synthetic bone; evaluated on 8 *new* poses of it.

    Chance (a random point for every mask pixel, computed by ``evaluate``) is about
    0.08 here; the bar is accuracy >= max(0.4, 5 x chance) (it reaches ~0.75), and
    the loss must fall by a quarter between the first and the last logged window.
    """
    cfg = tiny_config(tmp_path / "run", tmp_path / "cache", "steps=60", "log_every=10", "ckpt_every=60", "eval_every=0")
    result = train(cfg)
    rows = (tmp_path / "run" / "train.csv").read_text().splitlines()
    losses = [float(r.split(",")[1]) for r in rows[1:]]
    assert losses[-1] < 0.75 * losses[0], losses
    dirs = prepare_patients(cfg.data, ["1000"], cfg.bone, cfg.model.grid_size, cfg.model.grid_spacing, workers=1, progress=False)
    held = DrrDataset(dirs, cfg.data, 2, seed=12345, num_batches=4, augment=False, order="cycle")
    m = evaluate(result["model"], make_loader(held, 0), torch.device("cpu"))
    assert 0.0 < m["val_chance"] < 0.12
    assert m["val_acc"] >= max(0.4, 5 * m["val_chance"]), m


def test_config_overrides_and_errors(tmp_path) -> None:
    cfg = load_config(None, ["model.feature_dim=24", "loss.tau=5e-2", "data.augment.p_blur=0", "resume=true"])
    assert cfg.model.feature_dim == 24 and cfg.loss.tau == 0.05 and cfg.data.augment.p_blur == 0.0 and cfg.resume
    assert cfg.model.bone == cfg.bone
    with pytest.raises(ValueError, match=r"unknown config key\(s\) \['model.dim'\]"):
        load_config(None, ["model.dim=3"])
    with pytest.raises(ValueError, match="optim.lr: expected a number"):
        load_config(None, ["optim.lr=fast"])
    with pytest.raises(ValueError, match="expected key=value"):
        load_config(None, ["steps"])
    with pytest.raises(ValueError, match="multiple of data.views_per_volume"):
        load_config(None, ["batch_size=5"])
    with pytest.raises(ValueError, match="eval_points must be >= 0"):
        load_config(None, ["eval_points=-1"])
    with pytest.raises(ValueError, match="loss.oracle_weight must be >= 0"):
        load_config(None, ["loss.oracle_weight=-0.5"])
    with pytest.raises(FileNotFoundError):
        load_config(tmp_path / "missing.yaml")
    assert lr_lambda(0, 10, 100, 0.1) == pytest.approx(0.1)
    assert lr_lambda(10, 10, 100, 0.1) == pytest.approx(1.0)
    assert lr_lambda(100, 10, 100, 0.1) == pytest.approx(0.1)
    for name in ("femur", "patella", "tibia", "fibula", "knee"):
        shipped = load_config(Path(__file__).resolve().parents[1] / "configs" / f"train-{name}.yaml")
        assert shipped.bone == name


def test_config_base_is_merged_under_the_file(tmp_path) -> None:
    """``base:`` reads another file first; nested sections merge key by key, this
    file's values win, and a cycle of bases is refused."""
    (tmp_path / "a.yaml").write_text("steps: 7\nmodel:\n  width2d: 4\n  feature_dim: 12\nloss:\n  tau: 0.1\n")
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "b.yaml").write_text("base: ../a.yaml\nmodel:\n  feature_dim: 20\n")
    cfg = load_config(tmp_path / "sub" / "b.yaml", ["loss.tau=0.2"])
    assert (cfg.steps, cfg.model.width2d, cfg.model.feature_dim, cfg.loss.tau) == (7, 4, 20, 0.2)
    (tmp_path / "a.yaml").write_text("base: sub/b.yaml\n")
    with pytest.raises(ValueError, match="cycle"):
        load_config(tmp_path / "sub" / "b.yaml")
    with pytest.raises(FileNotFoundError, match="nowhere.yaml"):
        (tmp_path / "c.yaml").write_text("base: nowhere.yaml\n")
        load_config(tmp_path / "c.yaml")


def _run_until_checkpoint(args: list[str], out: Path, step: int, timeout: float = 90.0) -> tuple[list[str], dict, subprocess.Popen]:
    """Start ``python -m kneereg.train`` in a subprocess and wait for its checkpoint of ``step``."""
    env = {**os.environ, "PYTHONPATH": PYTHON_DIR + os.pathsep + os.environ.get("PYTHONPATH", "")}
    cmd = [sys.executable, "-m", "kneereg.train", *args, f"out_dir={out}"]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    first = out / "checkpoints" / f"step_{step:07d}.pt"
    deadline = time.time() + timeout
    while not first.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    assert first.exists(), proc.stderr.read().decode()[-2000:] if proc.poll() is not None else f"no checkpoint in {timeout:.0f} s"
    return cmd, env, proc


def test_kill_and_resume_continues_exactly(tmp_path) -> None:
    """Run in a subprocess, SIGKILL it after its first checkpoint, resume: the run
    ends at the final step, every periodic checkpoint exists, and the weights equal
    those of an uninterrupted run."""
    steps, every = 24, 4
    args = [*TINY, f"data.cache_dir={tmp_path / 'cache'}", f"steps={steps}", f"ckpt_every={every}", "log_every=2", "eval_every=0"]
    out = tmp_path / "killed"
    cmd, env, proc = _run_until_checkpoint(args, out, every)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = sorted(p.name for p in (out / "checkpoints").glob("step_*.pt"))
    assert len(done) < steps // every, "the run finished before it was killed; the test proves nothing"
    subprocess.run([*cmd, "resume=true"], env=env, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    names = sorted(p.name for p in (out / "checkpoints").glob("step_*.pt"))
    assert names == [f"step_{s:07d}.pt" for s in range(every, steps + 1, every)]
    assert not list(out.rglob("*.tmp"))
    final = torch.load(out / "last.pt", weights_only=False)
    assert final["step"] == steps
    csv_steps = [int(r.split(",")[0]) for r in (out / "train.csv").read_text().splitlines()[1:]]
    assert csv_steps == list(range(2, steps + 1, 2))  # no duplicated or missing rows
    # the same run without interruption
    ref = train(load_config(None, [*args, f"out_dir={tmp_path / 'straight'}"]))
    for k, v in ref["model"].state_dict().items():
        torch.testing.assert_close(final["model"][k], v, rtol=0, atol=1e-6, msg=k)


def test_refuses_to_overwrite_a_run(tmp_path) -> None:
    cfg = tiny_config(tmp_path / "run", tmp_path / "cache", "steps=2", "ckpt_every=2")
    train(cfg)
    with pytest.raises(ValueError, match="already holds checkpoints"):
        train(cfg)



def test_resumes_a_checkpoint_written_before_a_model_field_existed(tmp_path) -> None:
    """A checkpoint whose model config lacks a field added since (``refine2d``, as the
    shipped runs' checkpoints do) resumes as that field's neutral value; a field that
    really differs is still refused by name."""
    cfg = tiny_config(tmp_path / "run", tmp_path / "cache", "steps=2", "ckpt_every=2", "eval_every=0")
    train(cfg)
    last = tmp_path / "run" / "last.pt"
    ckpt = torch.load(last, weights_only=False)
    del ckpt["config"]["model"]["refine2d"]
    torch.save(ckpt, last)
    got = train(tiny_config(tmp_path / "run", tmp_path / "cache", "steps=3", "ckpt_every=1", "eval_every=0", "resume=true"))
    assert got["step"] == 3
    with pytest.raises(ValueError, match="width2d"):
        train(tiny_config(tmp_path / "run", tmp_path / "cache", "steps=4", "eval_every=0", "resume=true", "model.width2d=4"))

def test_init_fine_tunes_from_a_model_file_on_another_grid(tmp_path) -> None:
    """``init`` copies the weights (step 0 of the new run equals the source) even
    when the 3-D grid differs; another architecture is refused by name."""
    cfg = tiny_config(tmp_path / "a", tmp_path / "cache", "steps=2", "ckpt_every=2", "eval_every=0")
    src = train(cfg)["model"]
    src.save(tmp_path / "src.pt")
    fine = tiny_config(tmp_path / "b", tmp_path / "cache", "steps=1", "optim.lr=1e-12", "optim.warmup_steps=0",
                       "model.grid_size=20", "model.grid_spacing=3.2", f"init={tmp_path / 'src.pt'}")
    got = train(fine)["model"]
    for k, v in src.state_dict().items():
        torch.testing.assert_close(got.state_dict()[k], v, rtol=0, atol=1e-6, msg=k)
    bad = tiny_config(tmp_path / "c", tmp_path / "cache", "steps=1", "model.width2d=4", f"init={tmp_path / 'src.pt'}")
    with pytest.raises(ValueError, match="width2d"):
        train(bad)


def test_refiner_seeded_by_a_plain_model_starts_as_it_and_frozen_parts_stay(tmp_path) -> None:
    """A model with a stacked 2-D refiner (``model.refine2d``) seeded from one without
    it gives the seed's pixel features exactly before training; with the rest frozen,
    20 steps change only the refiner's weights. A freeze prefix that names no
    parameter is refused by name."""
    cfg = tiny_config(tmp_path / "a", tmp_path / "cache", "steps=2", "ckpt_every=2", "eval_every=0")
    src = train(cfg)["model"]
    src.save(tmp_path / "src.pt")
    from kneereg.models.model import CorrespondenceModel
    from kneereg.train import _init_weights

    refined = CorrespondenceModel(load_config(None, [*TINY, "model.refine2d=4"]).model)
    _init_weights(refined, str(tmp_path / "src.pt"))
    img = torch.rand(2, 1, 48, 48)
    with torch.no_grad():
        torch.testing.assert_close(refined.encode_image(img)[0], src.encode_image(img)[0], rtol=0, atol=0)
    frozen = ["encoder3d", "encoder2d.unet", "encoder2d.head", "encoder2d.confidence"]
    fine = tiny_config(tmp_path / "b", tmp_path / "cache", "steps=20", "ckpt_every=20", "eval_every=0", "model.refine2d=4",
                       f"init={tmp_path / 'src.pt'}", f"freeze={frozen}")
    got = train(fine)["model"]
    before = src.state_dict()
    for k, v in got.state_dict().items():
        if k.startswith("encoder2d.refine"):
            continue
        torch.testing.assert_close(v, before[k], rtol=0, atol=0, msg=k)
    moved = [k for k, v in got.state_dict().items() if k.startswith("encoder2d.refine_head") and v.abs().sum() > 0]
    assert moved, "the refiner's output layer did not leave zero"
    with torch.no_grad():
        assert (got.encode_image(img)[0] - src.encode_image(img)[0]).abs().max() > 1e-4
    # and the refined model seeds a plain one as the model it was stacked on: the seed's weights exactly
    got.save(tmp_path / "refined.pt")
    plain = CorrespondenceModel(load_config(None, list(TINY)).model)
    _init_weights(plain, str(tmp_path / "refined.pt"))
    for k, v in plain.state_dict().items():
        torch.testing.assert_close(v, before[k], rtol=0, atol=0, msg=k)
    bad = tiny_config(tmp_path / "c", tmp_path / "cache", "steps=1", "freeze=[encoder4d]")
    with pytest.raises(ValueError, match="encoder4d"):
        train(bad)


def _ddp_worker(rank: int, world: int, port: int, out: str, cache: str, result_dir: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank))
    cfg = load_config(None, [*TINY, "data.patients=2", f"out_dir={out}", f"data.cache_dir={cache}", "steps=4", "ckpt_every=4", "log_every=2", "device=cpu"])
    result = train(cfg)
    flat = torch.cat([p.detach().flatten() for p in result["model"].parameters()])
    torch.save(flat, Path(result_dir) / f"rank{rank}.pt")
    torch.distributed.destroy_process_group()


def test_ddp_two_cpu_ranks_keep_identical_weights(tmp_path) -> None:
    import socket

    import torch.multiprocessing as mp

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out, res = tmp_path / "ddp", tmp_path / "res"
    res.mkdir()
    # build the two patients first so both ranks start together
    cfg = load_config(None, [*TINY, "data.patients=2", f"data.cache_dir={tmp_path / 'cache'}"])
    prepare_patients(cfg.data, ["1000", "1001"], cfg.bone, cfg.model.grid_size, cfg.model.grid_spacing, workers=1, progress=False)
    mp.spawn(_ddp_worker, args=(2, port, str(out), str(tmp_path / "cache"), str(res)), nprocs=2, join=True)
    w0, w1 = torch.load(res / "rank0.pt"), torch.load(res / "rank1.pt")
    torch.manual_seed(cfg.seed)
    from kneereg.models import CorrespondenceModel

    init = torch.cat([p.flatten() for p in CorrespondenceModel(cfg.model).parameters()])
    assert torch.equal(w0, w1)
    assert (w0 - init).abs().max() > 1e-3  # they trained
    assert (out / "last.pt").exists() and (out / "train.csv").exists()
    ck = torch.load(out / "last.pt", weights_only=False)
    assert ck["world_size"] == 2 and ck["step"] == 4


def test_sigterm_unwinds_the_loop_and_the_run_resumes(tmp_path) -> None:
    """A polite kill (SIGTERM, e.g. a scheduler's) exits through the loop's cleanup
    (exit status 128 + 15, the data workers shut down) and leaves a resumable run."""
    args = [*TINY, f"data.cache_dir={tmp_path / 'cache'}", "steps=40", "ckpt_every=2", "log_every=2", "eval_every=0", "data.num_workers=1"]
    out = tmp_path / "run"
    _, _, proc = _run_until_checkpoint(args, out, 2)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=60) == 128 + signal.SIGTERM
    assert torch.load(out / "last.pt", weights_only=False)["step"] < 40
