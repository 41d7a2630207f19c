"""Nothing lost: an interrupted fit saves a checkpoint and resumes bit for bit."""

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch

from helpers import random_episodes, timeout
from torchrl_coda.diffusion.model import DiffusionConfig, TrajectoryDiffusion, load_checkpoint
from torchrl_coda.diffusion.sampler import HeunSamplerConfig  # noqa: F401 (used by CONFIG)
from torchrl_coda.diffusion.unet1d import UNet1DConfig  # noqa: F401 (used by CONFIG)

TESTS = Path(__file__).resolve().parent
CONFIG = "dict(horizon=4, unet=UNet1DConfig(dim=8), batch_size=8, num_knots=16, lr=1e-2, sampler=HeunSamplerConfig(num_steps=3))"


def config(cond_dim=0):
    return DiffusionConfig(**eval(CONFIG), cond_dim=cond_dim)  # the same text the subprocess uses


def data():
    return random_episodes(5, 10, generator=torch.Generator().manual_seed(0))


def build(cond_dim=0):
    torch.manual_seed(0)  # the initial weights come from torch's global RNG
    return TrajectoryDiffusion.from_data(data(), config(cond_dim))


def first_reward(windows, g):  # a condition that also draws from the training generator
    r = windows["next", "agent", "reward"][:, 0, 0]
    return r + 0.1 * torch.randn(r.shape, generator=g).to(r.device)


def assert_same_training_state(a: TrajectoryDiffusion, b: TrajectoryDiffusion):
    assert a.step == b.step
    for name in ("denoiser", "ema", "normalizer"):
        sa, sb = getattr(a, name).state_dict(), getattr(b, name).state_dict()
        assert sa.keys() == sb.keys()
        for k in sa:
            assert torch.equal(sa[k], sb[k]), (name, k)
    oa, ob = a.optimizer.state_dict()["state"], b.optimizer.state_dict()["state"]
    assert oa.keys() == ob.keys()
    for i in oa:
        for k in oa[i]:
            assert torch.equal(oa[i][k], ob[i][k]), ("optimizer", i, k)


def reference(steps=30, cond_dim=0, seed=1):
    model = build(cond_dim)
    g = torch.Generator().manual_seed(seed)
    model.fit(steps=steps, generator=g, progress=False, condition=first_reward if cond_dim else None)
    return model, g


@pytest.mark.parametrize("cond_dim", [0, 1])
def test_keyboard_interrupt_in_callback_saves_and_resumes_bitwise(tmp_path, cond_dim):
    path = tmp_path / "ckpt.pt"
    cond = first_reward if cond_dim else None
    model = build(cond_dim)

    def stop_at_12(step, loss):
        if step == 12:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        model.fit(steps=30, generator=torch.Generator().manual_seed(1), checkpoint_path=path,
                  checkpoint_every=5, callback=stop_at_12, progress=False, condition=cond)
    state = load_checkpoint(path)
    assert state["step"] == 12 and state["fit_target"] == 30 and state["generator"] is not None

    # resume into a fresh object with a fresh generator: the checkpoint's stream is restored
    resumed = TrajectoryDiffusion.from_data(data(), config(cond_dim))  # other initial weights
    g = torch.Generator().manual_seed(12345)
    losses = resumed.fit(data(), resume_from=path, generator=g, progress=False, condition=cond)
    assert len(losses) == 18 and resumed.step == 30
    ref, g_ref = reference(30, cond_dim)
    assert_same_training_state(resumed, ref)
    assert torch.equal(g.get_state(), g_ref.get_state())
    s = lambda m: m.sample_channels(8, generator=torch.Generator().manual_seed(2))  # noqa: E731
    assert torch.equal(s(resumed), s(ref))


def test_sigint_is_deferred_to_a_step_boundary_saved_and_reraised(tmp_path, request):
    path = tmp_path / "ckpt.pt"
    model = build()
    # a shell starts background jobs with SIGINT ignored (and an ignored signal stays ignored, see
    # below): give this test Python's own handler so it runs the same in a background job
    outer = signal.signal(signal.SIGINT, signal.default_int_handler)
    request.addfinalizer(lambda: signal.signal(signal.SIGINT, outer))
    before = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}

    def interrupt_at_12(step, loss):
        if step == 12:
            os.kill(os.getpid(), signal.SIGINT)

    with pytest.raises(KeyboardInterrupt):
        model.fit(steps=30, generator=torch.Generator().manual_seed(1), checkpoint_path=path,
                  callback=interrupt_at_12, progress=False)
    assert {sig: signal.getsignal(sig) for sig in before} == before  # handlers restored
    assert model.step == 12 and load_checkpoint(path)["step"] == 12

    # TrajectoryDiffusion.load + fit(data, steps=...): the restored generator is used
    resumed = TrajectoryDiffusion.load(path)
    assert resumed.generator is not None
    resumed.fit(data(), steps=18, progress=False)
    ref, _ = reference(30)
    assert_same_training_state(resumed, ref)


def test_handlers_only_during_fit_and_ignored_signals_stay_ignored(tmp_path):
    seen = []

    def probe(step, loss):
        seen.append(signal.getsignal(signal.SIGTERM))

    model = TrajectoryDiffusion.from_data(data(), config())
    old = signal.signal(signal.SIGTERM, signal.SIG_IGN)
    try:
        model.fit(steps=2, checkpoint_path=tmp_path / "c.pt", callback=probe, progress=False)
        assert seen == [signal.SIG_IGN, signal.SIG_IGN]
    finally:
        signal.signal(signal.SIGTERM, old)
    seen.clear()
    model.fit(steps=1, checkpoint_path=tmp_path / "c.pt", callback=probe, progress=False)
    assert seen[0] is not old and signal.getsignal(signal.SIGTERM) is old
    seen.clear()
    model.fit(steps=1, callback=probe, progress=False)  # no checkpoint_path: no handlers
    assert seen == [old]


def test_sigterm_in_a_subprocess_saves_a_checkpoint_that_resumes(tmp_path):
    ckpt, ready = tmp_path / "ckpt.pt", tmp_path / "ready"
    script = textwrap.dedent(f"""
        import sys, time, pathlib, torch
        sys.path.insert(0, {str(TESTS)!r})
        torch.set_num_threads(1)
        from helpers import random_episodes
        from torchrl_coda.diffusion.model import DiffusionConfig, TrajectoryDiffusion
        from torchrl_coda.diffusion.sampler import HeunSamplerConfig
        from torchrl_coda.diffusion.unet1d import UNet1DConfig
        data = random_episodes(5, 10, generator=torch.Generator().manual_seed(0))
        torch.manual_seed(0)
        model = TrajectoryDiffusion.from_data(data, DiffusionConfig(**{CONFIG}))
        def slow(step, loss):
            if step == 5:
                pathlib.Path({str(ready)!r}).write_text("5")
            time.sleep(0.02)
        model.fit(steps=400, generator=torch.Generator().manual_seed(1), checkpoint_path={str(ckpt)!r},
                  checkpoint_every=10**9, callback=slow, progress=False)
        print("finished without a signal")
    """)
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.Popen([sys.executable, "-c", script], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + timeout(60)
        while not ready.exists():
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "the fitting subprocess never reached step 5"
            time.sleep(0.02)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=timeout(60))
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGTERM, (out, err)
    assert "finished without a signal" not in out
    state = load_checkpoint(ckpt)
    assert 5 <= state["step"] < 400 and state["fit_target"] == 400

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        resumed = TrajectoryDiffusion.load(ckpt)
        resumed.fit(data(), resume_from=ckpt, progress=False)
        ref, _ = reference(400)
    finally:
        torch.set_num_threads(threads)
    assert resumed.step == 400
    assert_same_training_state(resumed, ref)


def test_resume_needs_steps_for_old_checkpoints(tmp_path):
    model, _ = reference(3)
    state = model.state()
    state["fit_target"] = None
    torch.save(state, tmp_path / "old.pt")
    with pytest.raises(ValueError, match="does not record how many steps its fit had left; pass steps="):
        model.fit(resume_from=tmp_path / "old.pt", progress=False)
    assert model.fit(resume_from=tmp_path / "old.pt", steps=2, progress=False) and model.step == 5
