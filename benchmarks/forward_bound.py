"""Where the network forward's time goes, and how fast fused kernels could make it (issue 13).

``benchmarks/sampler.py`` measures our sampler + network against k-diffusion's ``sample_heun`` +
the reference network. This benchmark asks how much of the gap to the issue's 2x could be closed
by fusing the forward's elementwise work, on the same 2HalfCheetah-shaped batch (n = 1000, C = 49,
H = 20, width-16 U-Net, 79 calls), in one process at ``--threads`` threads:

1. **Timed rows**, interleaved over ``--repeats`` rounds (medians): ``bare`` (79 forwards of the
   preconditioned network), ``unguided`` (``sample_channels``: sampler + traced network), and
   ``k_diffusion`` (``sample_heun`` + the reference network, ``benchmarks/reference_unet.py``);
   with ``--compile`` also ``bare_compiled`` (79 forwards of ``torch.compile(network)``, the
   compile time recorded apart).
2. **Profile** of one forward (``torch.profiler``, self CPU time per op) in classes: GEMMs
   (convolutions, ``addmm``, ``mm``), SiLU, LayerNorm, and the rest (adds, copies, ``addcmul``, ...).
3. **Microkernels** on every LayerNorm + SiLU site of the forward, at its own shape (rows = B L,
   width W, and for each block's second norm the per-sample embedding and per-step terms added
   first): PyTorch's ``silu(layer_norm(.))`` and ``silu`` alone, and - when a C compiler and an AVX2
   CPU are there - the hand-written AVX2 kernels of ``benchmarks/fused_norm_silu.c`` (one pass for
   adds + LayerNorm + SiLU; SiLU alone), with their max error against PyTorch.
4. **Bounds** on the speed-up over k-diffusion per network call (``t_kd`` = k-diffusion's time / 79),
   keeping the forward's GEMMs as profiled and the sampler's own per-call cost (``unguided -
   bare``) as measured, and replacing *every* other op of the forward (so adds, copies, embeddings
   cost nothing - optimistic) by:

   * ``fused_kernel``: the AVX2 fused kernel at each site;
   * ``silu_only``: the AVX2 SiLU alone at each site (a LayerNorm that costs nothing);
   * ``gemms_only``: nothing at all (the GEMMs and the sampler only).

   ``bound = t_kd / (gemm + elementwise + sampler)``; the issue's target is 2. Without k-diffusion
   installed (``pip install --no-deps k-diffusion==0.1.1``) the row and the bounds are left out.

    OMP_NUM_THREADS=1 python benchmarks/forward_bound.py --threads 1 --out benchmarks/results/forward_bound.json
    python benchmarks/forward_bound.py --threads 1 --n 200 --repeats 2 --out /tmp/fb.json   # quick
"""

from __future__ import annotations

import argparse
import ctypes
import datetime
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch
import torch.nn.functional as F

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from reference_unet import reference_denoiser_like  # noqa: E402
from sampler import (  # noqa: E402
    bare_forwards,
    benchmark_model,
    import_k_diffusion_sampling,
    interleaved_rounds,
    k_diffusion_heun,
)

from torchrl_coda.diffusion.schedule import karras_sigmas  # noqa: E402

GEMM_OPS = ("aten::mkldnn_convolution", "aten::addmm", "aten::mm", "aten::convolution_overrideable")
SILU_OPS = ("aten::silu", "aten::silu_")
NORM_OPS = ("aten::native_layer_norm",)
KERNEL_SOURCE = HERE / "fused_norm_silu.c"


def norm_sites(unet, n: int) -> list[dict]:
    """Every ``SiLU(LayerNorm(.))`` of a forward: rows, width, whether the embedding terms enter."""
    sites = []
    blocks = [*unet.down, unet.mid, *unet.up]
    levels = [*range(len(unet.down)), len(unet.down) - 1, *reversed(range(len(unet.up)))]
    for index, (block, level) in enumerate(zip(blocks, levels)):
        rows = n * unet.lengths[level]
        sites.append({"site": f"block{index}.norm1", "rows": rows, "width": block.norm1.normalized_shape[0],
                      "length": unet.lengths[level], "embedding": False})
        sites.append({"site": f"block{index}.norm2", "rows": rows, "width": block.norm2.normalized_shape[0],
                      "length": unet.lengths[level], "embedding": True})
    sites.append({"site": "out_norm", "rows": n * unet.lengths[0], "width": unet.out_norm.normalized_shape[0],
                  "length": unet.lengths[0], "embedding": False})
    return sites


def load_kernels() -> tuple[ctypes.CDLL | None, str]:
    """``benchmarks/fused_norm_silu.c`` compiled and loaded, or ``(None, why not)``."""
    if platform.machine().lower() not in ("x86_64", "amd64"):
        return None, f"not an x86-64 CPU ({platform.machine()}); AVX2 kernels skipped"
    if torch.backends.cpu.get_cpu_capability() not in ("AVX2", "AVX512"):
        return None, f"CPU capability {torch.backends.cpu.get_cpu_capability()}: no AVX2; kernels skipped"
    cc = shutil.which(os.environ.get("CC", "cc"))
    if cc is None:
        return None, "no C compiler (cc); AVX2 kernels skipped"
    out = Path(tempfile.mkdtemp(prefix="fused_norm_silu_")) / "fused_norm_silu.so"
    cmd = [cc, "-O3", "-mavx2", "-mfma", "-shared", "-fPIC", str(KERNEL_SOURCE), "-o", str(out)]
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        return None, f"{' '.join(cmd)} failed: {done.stderr.strip()[:300]}"
    lib = ctypes.CDLL(str(out))
    lib.silu.restype = None
    lib.silu.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_long]
    lib.norm_silu.restype = ctypes.c_int
    lib.norm_silu.argtypes = [ctypes.c_void_p] * 2 + [ctypes.c_long] * 3 + [ctypes.c_void_p] * 4 + [ctypes.c_float]
    version = subprocess.run([cc, "--version"], capture_output=True, text=True).stdout.splitlines()[0]
    return lib, f"{' '.join(cmd)} ({version})"


def per_element_ns(fn, elements: int, repeats: int, calls: int = 20) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(calls):
            fn()
        times.append((time.perf_counter() - t) / calls)
    return statistics.median(times) / elements * 1e9


def microkernels(sites: list[dict], lib, repeats: int) -> list[dict]:
    """Per site: ns per element of PyTorch's and (with ``lib``) the AVX2 kernels, and their error."""
    gen = torch.Generator().manual_seed(0)
    out = []
    for site in sites:
        rows, width, length = site["rows"], site["width"], site["length"]
        x = torch.randn(rows, width, generator=gen)
        gamma, beta = 1 + 0.1 * torch.randn(width, generator=gen), 0.1 * torch.randn(width, generator=gen)
        e = torch.randn(rows // length, width, generator=gen) if site["embedding"] else None
        p = torch.randn(length, width, generator=gen) if site["embedding"] else None

        def torch_path():
            h = x if e is None else (x.view(-1, length, width) + e[:, None]).add_(p).view(rows, width)
            return F.silu(F.layer_norm(h, (width,), gamma, beta, 1e-5), inplace=True)

        y = torch.empty_like(x)
        row = dict(site)
        row["torch_norm_silu_ns"] = per_element_ns(torch_path, x.numel(), repeats)
        row["torch_silu_ns"] = per_element_ns(lambda: torch.nn.functional.silu(x), x.numel(), repeats)
        if lib is not None:
            args = (x.data_ptr(), y.data_ptr(), rows, width, length, e.data_ptr() if e is not None else None,
                    p.data_ptr() if p is not None else None, gamma.data_ptr(), beta.data_ptr(), 1e-5)
            if lib.norm_silu(*args) != 0:
                raise RuntimeError(f"fused_norm_silu.c does not handle {site}")
            row["fused_max_abs_error"] = float((y - torch_path()).abs().max())
            row["fused_norm_silu_ns"] = per_element_ns(lambda: lib.norm_silu(*args), x.numel(), repeats)
            lib.silu(x.data_ptr(), y.data_ptr(), x.numel())
            row["avx2_silu_max_abs_error"] = float((y - F.silu(x)).abs().max())
            row["avx2_silu_ns"] = per_element_ns(lambda: lib.silu(x.data_ptr(), y.data_ptr(), x.numel()),
                                                 x.numel(), repeats)
        out.append(row)
    return out


def profile_forward(net, x, sigma, forwards: int = 10) -> dict:
    """Self CPU ms per forward of each op class (GEMM, SiLU, LayerNorm, rest), and per op."""
    from torch.profiler import ProfilerActivity, profile

    with torch.no_grad():
        net(x, sigma)
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            for _ in range(forwards):
                net(x, sigma)
    per_op = {e.key: e.self_cpu_time_total / 1e3 / forwards for e in prof.key_averages()}
    classes = {"gemm": GEMM_OPS, "silu": SILU_OPS, "layer_norm": NORM_OPS}
    ms = {c: sum(v for k, v in per_op.items() if k in ops) for c, ops in classes.items()}
    ms["rest"] = sum(per_op.values()) - sum(ms.values())
    top = dict(sorted(per_op.items(), key=lambda kv: -kv[1])[:15])
    return {"ms_per_forward": ms, "top_ops_ms_per_forward": top}


def main() -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", type=int, default=1000, help="trajectories per batch")
    p.add_argument("--horizon", type=int, default=20)
    p.add_argument("--repeats", type=int, default=5, help="interleaved rounds of the timed rows")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--compile", action="store_true", help="also time torch.compile(network) (slow to compile)")
    p.add_argument("--out", default="benchmarks/results/forward_bound.json")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    device = torch.device("cpu")
    load_before = os.getloadavg()

    layout, config, model = benchmark_model(args.n, args.horizon, device)
    net = model.ema.module
    ref = reference_denoiser_like(net).requires_grad_(False)
    kds, kd_note = import_k_diffusion_sampling()  # without it: no k_diffusion row and no bounds
    c, h, n, s = layout.num_channels, config.horizon, args.n, config.sampler
    sigmas32 = karras_sigmas(s.num_steps, s.sigma_min, s.sigma_max, s.rho).float()
    calls = 2 * s.num_steps - 1
    x, sigma = torch.randn(n, c, h), torch.full((n,), 1.0)

    rows = {"bare": bare_forwards(net, x, sigma, calls),
            "unguided": lambda: model.sample_channels(n, generator=torch.Generator().manual_seed(0))}
    if kds is not None:
        rows["k_diffusion"] = k_diffusion_heun(kds, ref, (n, c, h), sigmas32, s, device)
    compile_s = None
    if args.compile:
        compiled = torch.compile(net, dynamic=False)
        t = time.perf_counter()
        with torch.no_grad():
            compile_diff = float((compiled(x, sigma) - net(x, sigma)).abs().max())
        compile_s = time.perf_counter() - t
        rows["bare_compiled"] = bare_forwards(compiled, x, sigma, calls)
    times, rates = interleaved_rounds(rows, args.repeats, device, lambda: None)
    seconds = {k: statistics.median(t["wall"] for t in v) for k, v in times.items()}

    profile = profile_forward(net, x, sigma)
    lib, kernel_note = load_kernels()
    sites = microkernels(norm_sites(net.net, n), lib, args.repeats)
    load_after = os.getloadavg()

    # per network call, ms
    t_fwd, t_call = (seconds[k] / calls * 1e3 for k in ("bare", "unguided"))
    t_kd = seconds["k_diffusion"] / calls * 1e3 if kds is not None else None
    prof = profile["ms_per_forward"]
    scale = t_fwd / sum(prof.values())  # the profile's shares, on the timed forward
    gemm = prof["gemm"] * scale
    sampler_ms = t_call - t_fwd
    elements = {site["site"]: site["rows"] * site["width"] for site in sites}

    def site_ms(key):
        return sum(site[key] * elements[site["site"]] for site in sites) / 1e6

    elementwise = {"now": t_fwd - gemm, "gemms_only": 0.0}
    if lib is not None:
        elementwise["fused_kernel"] = site_ms("fused_norm_silu_ns")
        elementwise["silu_only"] = site_ms("avx2_silu_ns")
    bounds = {k: t_kd / (gemm + v + sampler_ms) for k, v in elementwise.items()} if kds is not None else None

    result = {
        "benchmark": "forward_bound",
        "date": datetime.datetime.now().isoformat(timespec="seconds"),
        "torch": torch.__version__, "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "platform": platform.platform(), "processor": platform.processor(),
        "threads": torch.get_num_threads(), "n": n, "channels": c, "horizon": h, "network_calls": calls,
        "load_average_before_after": [load_before, load_after],
        "k_diffusion": kd_note, "kernels": kernel_note,
        "seconds": seconds, "all_seconds": times,
        "matmul_flops_per_s": statistics.median(r["wall"] for r in rates), "all_matmul_flops_per_s": rates,
        "ms_per_call": {"forward": t_fwd, "sampler_call": t_call, "sampler_overhead": sampler_ms,
                        "k_diffusion_call": t_kd, "gemm": gemm, "elementwise_now": t_fwd - gemm},
        "profile": profile,
        "norm_silu_elements_per_forward": sum(elements.values()),
        "sites": sites,
        "elementwise_ms_per_forward": elementwise,
        "k_diffusion_over_ours_bound": bounds,
        "k_diffusion_over_ours_now": seconds["k_diffusion"] / seconds["unguided"] if kds is not None else None,
        "target": 2.0,
    }
    if compile_s is not None:
        result["compile"] = {"compile_and_first_call_s": compile_s, "max_abs_diff": compile_diff,
                             "compiled_over_eager": seconds["bare_compiled"] / seconds["bare"]}
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(result, f, indent=1)

    print(f"{kd_note}\n{kernel_note}\n{n} trajectories, {calls} calls, {torch.get_num_threads()} thread(s), "
          f"matmul {result['matmul_flops_per_s'] / 1e9:.0f} GFLOP/s")
    print("ms per call: " + ", ".join(f"{k} {v:.1f}" for k, v in result["ms_per_call"].items() if v is not None))
    print("profiled ms per forward: " + ", ".join(f"{k} {v:.1f}" for k, v in prof.items()))
    print(f"{'site':>14} {'rows':>6} {'W':>3} {'torch ln+silu':>13} {'torch silu':>10} {'fused':>6} {'avx2 silu':>9}  ns/elem; max |error|")
    for site in sites:
        print(f"{site['site']:>14} {site['rows']:6d} {site['width']:3d} {site['torch_norm_silu_ns']:13.2f} "
              f"{site['torch_silu_ns']:10.2f} {site.get('fused_norm_silu_ns', float('nan')):6.2f} "
              f"{site.get('avx2_silu_ns', float('nan')):9.2f}  {site.get('fused_max_abs_error', float('nan')):.1e}")
    if bounds is None:
        print("no k-diffusion: no bounds")
        bounds = {}
    else:
        print(f"k-diffusion / ours now: {result['k_diffusion_over_ours_now']:.2f}")
    for k, v in bounds.items():
        print(f"  bound, elementwise = {k:>12} ({elementwise[k]:5.1f} ms/forward): {v:.2f}  (target 2)")
    if compile_s is not None:
        print(f"torch.compile: {compile_s:.0f} s to compile, compiled/eager {result['compile']['compiled_over_eager']:.3f}, "
              f"max |diff| {compile_diff:.1e}")
    return result


if __name__ == "__main__":
    main()
