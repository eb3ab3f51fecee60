"""The fused C trainer computes the same losses, gradients and Adam steps as autograd and torch; every
build of it computes the same up to rounding, and in deterministic mode to the bit on any thread count;
its module checks what it is given."""

import hashlib
import platform
import subprocess
import sys

import numpy as np
import pytest
import torch

from curvvae import native
from curvvae.models import fused
from curvvae.models.vae import VAE, VAEConfig, curvature_penalty, kl_term, reconstruction_loss
from curvvae.train import portable_init
from tests.sampling_oracle import BatchSampler


def _setup(time_input: bool, batch: int = 33, samples: int = 40, seed: int = 0, threads: int = 2, gamma=0.7,
           beta=0.3, lr=1e-3, variant=None, deterministic=False, scale=1.0, flush=False):
    torch.manual_seed(seed)
    cfg = VAEConfig(data_dim=7, latent_dim=3, hidden=(64,), time_input=time_input, beta=beta, gamma=gamma,
                    curv_samples=samples)
    m32 = VAE(cfg)
    if deterministic:  # torch's own initialisation runs kernels picked by CPU
        portable_init(m32, seed)
    m64 = VAE(cfg).double()
    m64.load_state_dict(m32.state_dict())
    rng = np.random.default_rng(seed)
    data, times = (rng.normal(size=(5, 16, 7)), np.linspace(0, 1, 16)) if time_input else (rng.normal(size=(80, 7)), None)
    sampler = fused.CSampler(data * scale, times, batch, 3, samples, seed, variant=variant, deterministic=deterministic)
    if flush:  # flush-to-zero after numpy has read the data in, before the trainer's threads start (they inherit it)
        torch.set_flush_denormal(True)
    trainer = fused.FusedTrainer(m32, sampler, lr=lr, threads=threads)
    return m32, m64, sampler, trainer


# every build of the kernels this CPU runs: the baseline, and the instruction-set levels above it
LEVELS = ("x86-64-v3", "x86-64-v4")
RUNNABLE = [v for v in LEVELS if fused.kernels("baseline").cpu_runs(v)]
BUILDS = ["baseline", *RUNNABLE]


def _f64(a, dtype=np.float64):
    return torch.from_numpy(np.asarray(a, dtype=dtype))


def _autograd_terms(model, s, time_input, dtype=np.float64):
    xin = _f64(s.xin, dtype)
    x_a, t_a = (xin[:, :-1], xin[:, -1]) if time_input else (xin, None)
    mu, lv = model.encode(x_a, t_a)
    z = mu + (0.5 * lv).exp() * _f64(s.eps, dtype)
    recon = reconstruction_loss(model.decode(z, _f64(s.tb[:, 0], dtype) if time_input else None), _f64(s.xb, dtype))
    return recon, kl_term(mu, lv), z


def _assert_close(got, want, rtol):
    for g, w in zip(got, want):
        scale = max(w.abs().max().item(), 1e-6)
        assert (g.double() - w).abs().max().item() <= rtol * scale + 1e-7, (g.double() - w).abs().max().item() / scale


@pytest.mark.parametrize("variant", BUILDS)
@pytest.mark.parametrize("time_input", [True, False])
@pytest.mark.parametrize("threads", [1, 2, 3])
def test_recon_and_kl_and_their_gradients_match_autograd(time_input, threads, variant):
    m32, m64, s, tr = _setup(time_input, threads=threads, variant=variant)
    s.sample_batch()
    recon, kl, z = _autograd_terms(m64, s, time_input)
    (recon + 0.3 * kl).backward()
    sse, kl_f, z_f = tr.recon()
    assert sse == pytest.approx(recon.item(), rel=1e-5)
    assert kl_f == pytest.approx(kl.item(), rel=1e-5)
    assert np.allclose(z_f, z.detach().numpy(), atol=1e-5)
    _assert_close(tr.gradients(), [p.grad for p in m64.parameters()], 1e-4)
    tr.close()


@pytest.mark.parametrize("variant", BUILDS)
@pytest.mark.parametrize("time_input", [True, False])
def test_curvature_and_its_gradients_match_autograd(time_input, variant):
    m32, m64, s, tr = _setup(time_input, seed=3, variant=variant)
    s.sample_batch()
    _, _, z = tr.recon()
    tr.gradients()  # drop the reconstruction's gradients
    s.sample_curvature(z, 2e-3, (1.0, 2.0), 1e-8)
    pts = _f64(s.points)
    curv = curvature_penalty(m64.decode, pts[:, :3], _f64(s.steps), pts[:, 3:] if time_input else None)
    (0.7 * curv).backward()
    value = tr.curvature()
    got, want = tr.gradients(), [p.grad if p.grad is not None else torch.zeros_like(p) for p in m64.parameters()]
    tr.close()
    assert value == pytest.approx(0.7 * curv.item(), rel=1e-3)
    _assert_close(got[4:], want[4:], 2e-3)  # decoder
    for g in got[:4]:  # the curvature term never reaches the encoder
        assert g.abs().max().item() == 0.0


def test_the_step_takes_torch_adams_step():
    m32, _, s, tr = _setup(True, gamma=0.0, lr=1e-2)
    ref = VAE(m32.config)
    ref.load_state_dict(m32.state_dict())
    opt = torch.optim.Adam(ref.parameters(), lr=1e-2)
    for _ in range(3):
        recon_f, kl_f, _ = tr.step()  # samples into s's buffers, then updates its own weights
        opt.zero_grad()
        recon, kl, _ = _autograd_terms(ref, s, True, np.float32)  # same batch
        (recon + 0.3 * kl).backward()
        opt.step()
        assert recon_f == pytest.approx(recon.item(), rel=1e-5)
    tr.export()
    tr.close()
    for (name, p), q in zip(m32.state_dict().items(), ref.state_dict().values()):
        assert (p - q).abs().max().item() < 1e-5, name


def test_thread_count_changes_the_result_only_by_rounding():
    results = []
    for threads in (1, 2):
        m32, _, s, tr = _setup(True, batch=64, samples=64, seed=5, threads=threads, lr=1e-3)
        out = tr.step()
        tr.export()
        tr.close()
        results.append((out, torch.cat([p.detach().flatten() for p in m32.parameters()])))
    assert results[0][0] == pytest.approx(results[1][0], rel=1e-5)
    # Adam's first step moves every weight by about +-lr, so a gradient whose sign is decided by
    # rounding may flip; all others agree to rounding.
    diff = (results[0][1] - results[1][1]).abs()
    assert (diff < 1e-6).float().mean().item() > 0.999 and diff.max().item() <= 2.1e-3


# --- deterministic mode: the same bits on every build and thread count ----------------------------


def _bits(*arrays) -> list[bytes]:
    return [np.ascontiguousarray(a).tobytes() for a in arrays]


def _steps(time_input=True, steps=4, flush=False, **kw):
    """Weights, Adam moments and the losses after a few full steps (curvature term included), as bytes;
    flush: with flush-to-zero set (torch.set_flush_denormal) while the trainer runs."""
    try:
        _, _, s, tr = _setup(time_input, batch=40, samples=48, seed=7, flush=flush, **kw)
        losses = np.array([tr.step() for _ in range(steps)])
        if flush:  # the caller's environment is still in force: the trainer restored it
            assert np.float32(1e-39) * np.float32(1.0) == 0.0
    finally:
        if flush:
            torch.set_flush_denormal(False)
    out = _bits(tr.w, tr._m1, tr._m2, losses, s.eps, s.points, s.steps)
    threads = tr.threads
    tr.close()
    s.close()
    return out, threads


def _leg(level: str, threads: int):
    needs = {"x86-64-v3": "AVX2, FMA", "x86-64-v4": "AVX-512"}
    return pytest.param(level, threads, id=f"{level}-{threads}-threads", marks=pytest.mark.skipif(
        level != "baseline" and level not in RUNNABLE, reason=f"this CPU does not run the {level} build "
                                                              f"({needs.get(level)})"))


# the AVX-512 build is compared where the CPU runs it (x86-64-v4 is not this project's test machines')
@pytest.mark.parametrize("variant,threads", [_leg("baseline", 2), _leg("baseline", 3), _leg("x86-64-v3", 1),
                                             _leg("x86-64-v3", 2),
                                             *([_leg("x86-64-v4", 2)] if "x86-64-v4" in RUNNABLE else [])])
@pytest.mark.parametrize("time_input", [True, False])
def test_deterministic_mode_trains_the_same_bits_on_every_build_and_thread_count(time_input, variant, threads):
    want, _ = _steps(time_input, variant="baseline", threads=1, deterministic=True)
    got, ran = _steps(time_input, variant=variant, threads=threads, deterministic=True)
    assert ran == threads
    for name, g, w in zip(("weights", "adam m1", "adam m2", "losses", "eps", "points", "steps"), got, want):
        assert g == w, name


def test_the_default_mode_rounds_differently_on_other_thread_counts_and_builds():
    """What deterministic mode removes (and what the test above would see): the default mode's sums follow
    the thread count, and the x86-64-v3 build's multiply-adds round once."""
    one, _ = _steps(variant="baseline", threads=1)
    assert _steps(variant="baseline", threads=2)[0][0] != one[0]
    if "x86-64-v3" in RUNNABLE:
        assert _steps(variant="x86-64-v3", threads=1)[0][0] != one[0]


def test_deterministic_mode_ignores_the_callers_flush_to_zero():
    """torch.set_flush_denormal(True) makes subnormal numbers zero in this thread and in the trainer's workers,
    which inherit it; deterministic mode computes in IEEE-754's default environment, then restores the caller's."""
    if not torch.set_flush_denormal(False):
        pytest.skip("this CPU cannot flush subnormal numbers to zero")
    tiny = 1e-39  # subnormal floats in the data: flushing them to zero changes every step
    det = dict(threads=2, deterministic=True, scale=tiny)
    assert _steps(flush=True, **det)[0] == _steps(**det)[0]
    assert _steps(threads=2, scale=tiny, flush=True)[0] != _steps(threads=2, scale=tiny)[0]  # the default mode's


# sha256 of the weights after _steps(deterministic=True): the same on every CPU and build; a machine where
# this fails computes deterministic mode differently (or the arithmetic was changed on purpose: update it)
DETERMINISTIC_WEIGHTS_SHA256 = {True: "6dba3e751d9a0f76b86da8739dc3f4445ba99d035a8140033b178a50b532b845",
                               False: "9b3c6790bed86f61633a617ff0aace334ebb1e0b25f8b1365f152e4457eadac4"}


@pytest.mark.parametrize("time_input", [True, False])
def test_deterministic_weights_are_the_recorded_ones(time_input):
    got, _ = _steps(time_input, threads=2, deterministic=True)
    assert hashlib.sha256(got[0]).hexdigest() == DETERMINISTIC_WEIGHTS_SHA256[time_input]


def test_deterministic_mode_runs_on_at_most_its_parts():
    lib = fused.kernels()
    _, _, s, tr = _setup(True, threads=lib.DETERMINISTIC_PARTS + 1, deterministic=True)
    assert tr.threads == lib.DETERMINISTIC_PARTS and tr._acc.shape[0] == lib.DETERMINISTIC_PARTS
    tr.close()


@pytest.mark.parametrize("time_input", [True, False])
def test_the_c_sampler_draws_what_the_numpy_sampler_draws(time_input):
    rng = np.random.default_rng(0)
    data, times = (rng.normal(size=(6, 16, 7)), np.linspace(0, 1, 16)) if time_input else (rng.normal(size=(90, 7)), None)
    c, py = fused.CSampler(data, times, 4000, 3, 4000, 1), BatchSampler(data, times, 4000, 3, 4000, 1)
    table = c.table
    for s in (c, py):
        s.sample_batch()
        # every encoder input is a row of the table; targets come from the same demonstration
        rows = {tuple(r) for r in table.round(6)}
        assert all(tuple(r) in rows for r in s.xin.round(6)[:200])
        assert abs(s.eps.mean()) < 0.05 and abs(s.eps.std() - 1) < 0.05
        z = np.random.default_rng(2).normal([1.0, -2.0, 0.5], [0.5, 1.0, 2.0], size=(4000, 3)).astype(np.float32)
        s.sample_curvature(z, 1e-3, (1.0, 2.0), 1e-8)
        assert np.allclose(s.points[:, :3].mean(0), z.mean(0), atol=0.1)
        assert np.allclose(s.points[:, :3].std(0), z.std(0), rtol=0.05)
        lengths = np.linalg.norm(s.steps, axis=1)
        assert np.allclose(lengths, lengths[0], rtol=1e-5) and 1e-3 <= lengths[0] <= 2e-3
    if time_input:  # decode targets come from the encoded sample's own demonstration
        T = 16
        src = {tuple(r): i // T for i, r in enumerate(table[:, :7].round(6))}
        a = [src[tuple(r)] for r in c.xin[:, :7].round(6)]
        b = [src[tuple(r)] for r in c.xb.round(6)]
        assert a == b
    c.close()


# --- the builds: one per instruction-set level, the best one the CPU runs picked at import --------


def _cpu_flags() -> set[str]:
    try:
        text = open("/proc/cpuinfo").read()
    except OSError:
        return set()
    return set(next((ln for ln in text.splitlines() if ln.startswith("flags")), "").split())


@pytest.mark.skipif(platform.machine() != "x86_64" or not _cpu_flags(), reason="an x86-64 Linux CPU")
def test_the_build_imported_is_the_highest_level_the_cpu_reports():
    flags = _cpu_flags()
    v3 = {"avx", "avx2", "fma", "bmi1", "bmi2", "f16c", "movbe", "abm"} <= flags  # abm: lzcnt
    v4 = v3 and {"avx512f", "avx512bw", "avx512cd", "avx512dq", "avx512vl"} <= flags
    assert fused.variant() == ("x86-64-v4" if v4 else "x86-64-v3" if v3 else "baseline")
    assert [v for v in LEVELS if fused.kernels("baseline").cpu_runs(v)] == ["x86-64-v3"] * v3 + ["x86-64-v4"] * v4


def _train_steps(variant: str, steps: int = 3):
    torch.manual_seed(0)
    cfg = VAEConfig(data_dim=7, latent_dim=3, hidden=(64,), time_input=True, beta=0.3, gamma=0.0, curv_samples=40)
    model = VAE(cfg)
    data = np.random.default_rng(0).normal(size=(5, 16, 7))
    s = fused.CSampler(data, np.linspace(0, 1, 16), 33, 3, 40, 0, variant=variant)
    tr = fused.FusedTrainer(model, s, lr=1e-3, threads=1)
    losses = [tr.step() for _ in range(steps)]
    tr.export()
    tr.close()
    return model, s, np.array(losses)


@pytest.mark.parametrize("variant", RUNNABLE)
def test_every_build_trains_and_decodes_as_the_baseline_does_up_to_rounding(variant):
    ref_model, ref_s, ref_losses = _train_steps("baseline")
    model, s, losses = _train_steps(variant)
    assert fused.FusedTrainer(model, s, lr=1e-3).sampler.lib.VARIANT == variant
    # the same batches (integer draws), the same normals up to the last bits of log and sqrt
    assert np.array_equal(s.xb, ref_s.xb) and np.array_equal(s.xin, ref_s.xin)
    assert np.allclose(s.eps, ref_s.eps, rtol=1e-6, atol=1e-6)
    # Without the curvature term (whose finite differences jump where a step crosses a ReLU's kink, so
    # that rounding can flip the sign of a whole gradient: the autograd tests above bound it per build)
    # the builds' steps agree to rounding. Adam's first steps move a weight by about +-lr, so a
    # gradient whose sign rounding decides may flip.
    assert np.allclose(losses, ref_losses, rtol=1e-5)
    diff = torch.cat([(p - q).abs().flatten() for p, q in zip(model.parameters(), ref_model.parameters())])
    assert (diff < 1e-6).float().mean().item() > 0.999 and diff.max().item() <= 6.1e-3
    z, t = np.random.default_rng(1).normal(size=(4, 3)), np.linspace(0, 1, 37)
    got, want = fused.GridDecoder(ref_model, variant=variant)(z, t), fused.GridDecoder(ref_model, variant="baseline")(z, t)
    assert np.allclose(got, want, rtol=1e-5, atol=1e-6)


def test_an_unknown_or_unrunnable_build_is_refused():
    with pytest.raises(ValueError, match="unknown kernel variant 'avx9'"):
        fused.kernels("avx9")
    for level in set(LEVELS) - set(RUNNABLE):
        with pytest.raises(native.NativeUnavailable, match=f"does not run the {level} build"):
            fused.kernels(level)


def test_the_kernels_refuse_arrays_of_the_wrong_type_or_size_naming_them():
    lib = fused.kernels()
    s = fused.CSampler(np.zeros((40, 7)), None, 16, 3, 10, 0)
    curv = dict(step=1e-3, jitter_lo=1.0, jitter_hi=2.0, cov_jitter=1e-8)
    with pytest.raises(TypeError, match="z_noisy must be float32, got buffer format 'd'"):
        lib.sampler_curvature(sampler=s.handle, z_noisy=np.zeros((16, 3)), **curv)
    with pytest.raises(ValueError, match="z_noisy has 15 numbers, expected 48"):
        lib.sampler_curvature(sampler=s.handle, z_noisy=np.zeros((5, 3), np.float32), **curv)
    with pytest.raises(TypeError, match="z_noisy must be a C-contiguous float32 array"):
        lib.sampler_curvature(sampler=s.handle, z_noisy=np.zeros((3, 16), np.float32).T, **curv)
    # every argument by name: a positional call is refused, showing the signature
    with pytest.raises(TypeError, match=r"sampler_curvature\(\) takes its arguments by name only: it is "
                                        r"sampler_curvature\(\*, sampler, z_noisy, step"):
        lib.sampler_curvature(s.handle, np.zeros((16, 3), np.float32), 1e-3, 1.0, 2.0, 1e-8)
    new = dict(table=s.table, times=s.times, T=1, dim=7, n_t=0, batch=16, latent_dim=3, curv_samples=10, xin=s.xin,
               xb=s.xb, tb=s.tb, eps=s.eps, points=s.points, steps=s.steps, seed=0, deterministic=False)
    with pytest.raises(TypeError, match="xin must be a writable"):
        ro = s.xin.copy()
        ro.flags.writeable = False
        lib.sampler_new(**{**new, "xin": ro})
    with pytest.raises(ValueError, match="table: 20 numbers are not whole rows of 7"):
        lib.sampler_new(**{**new, "table": np.zeros(20, np.float32)})
    with pytest.raises(ValueError, match="sampler: unsupported sizes .* batch 1"):
        lib.sampler_new(**{**new, "batch": 1})
    with pytest.raises(TypeError, match="sampler_new: batch must be an int, got float"):
        lib.sampler_new(**{**new, "batch": 16.0})
    with pytest.raises(TypeError, match="sampler_new.. is missing the argument 'deterministic'"):
        lib.sampler_new(**{k: v for k, v in new.items() if k != "deterministic"})
    with pytest.raises(ValueError, match="do not fit together"):  # a trajectory model on pose data
        torch.manual_seed(0)
        fused.FusedTrainer(VAE(VAEConfig(data_dim=7, latent_dim=3, hidden=(16,), time_input=True)), s, lr=1e-3)
    s.close()
    with pytest.raises(ValueError, match="the sampler is closed"):
        s.sample_batch()


def test_a_trainer_keeps_its_sampler_and_refuses_steps_once_closed():
    m32, _, s, tr = _setup(True)
    del s  # the trainer holds the sampler's capsule: its buffers stay valid
    tr.sampler = None
    assert all(np.isfinite(tr.step()))
    tr.close()
    with pytest.raises(ValueError, match="the trainer is closed"):
        tr.step()


MISSING = """
import sys
sys.modules["curvvae.models._fused_vae"] = None  # as on an install whose native modules were not built
import numpy as np
from curvvae import native
from curvvae.models.vae import VAEConfig
from curvvae.train import TrainConfig, train_vae
for fused in ("auto", "off"):
    try:
        train_vae(VAEConfig(data_dim=7, latent_dim=3, hidden=(16,), time_input=False), TrainConfig(batches=1, fused=fused),
                  np.zeros((10, 7)), None, progress=False)
    except native.NativeUnavailable as e:
        print(e)
"""


def test_without_the_native_module_training_refuses_naming_it():
    out = subprocess.run([sys.executable, "-c", MISSING], capture_output=True, text=True, timeout=120, check=True)
    lines = out.stdout.strip().splitlines()
    assert len(lines) == 2, out
    for line in lines:
        assert "needs the native module curvvae.models._fused_vae, which is not built here" in line, line
