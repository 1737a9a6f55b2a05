#!/usr/bin/env python3
"""efc against HCIPy on the same bench, one thread each (issue 16, item 1).

Builds the bench of a configuration file (default config/hcst-t.toml) in
HCIPy 0.7 -- the same N samples across the pupil, the same grey-edged
circular pupil and Lyot stop (8x8 supersampled), a charge-l
``VortexCoronagraph`` with HCIPy's own multi-scale defaults (q = 1024,
scaling_factor = 4, window_size = 32), a ``DeformableMirror`` with HCIPy's
Gaussian influence functions of efc's pitch and coupling, the fiber's Gaussian
mode (``make_gaussian_fiber_mode``, ``SingleModeFiberInjection``) on efc's
window, efc's camera grid -- and times, at each N, in HCIPy and in efc
(``shared/wfsc/examples/time_optics.rs``, run through cargo):

* one propagation of a DM command to the fiber (DM -> vortex -> Lyot -> fibxel),
* efc's fibxel at the floor (no propagation: the pupil field's inner
  product with the fiber's pupil-plane mode), against HCIPy's propagation,
* one camera image,
* the fibxel Jacobian: HCIPy by actuator pokes (one-sided, one propagation
  per controlled actuator plus the unpoked one) and by its adjoint (the
  fiber mode propagated back once with the propagators' ``backward``, then
  one sparse product with the influence functions per linearisation); efc by
  its adjoint (``Bench::fibxel_jacobian``),
* one fiber-EFC iteration with the configured probe pairs: relinearisation
  (adjoint Jacobian and its SVD), 1 unprobed + 2 x pairs probed
  fibxels (efc at the floor, HCIPy by propagation), probe plan, pairwise
  estimate, EFC step,

and prints the medians, wall clock and CPU time, and HCIPy/efc. It also
checks that the two benches compute the same thing: the SMF NI, camera
intensities and Jacobian norm of an aberration-free bench at the same DM
command agree within a tolerance (default 5 %).

Both run on one thread: the BLAS/OpenMP/numexpr thread counts are set to 1
before numpy is imported and HCIPy's FFT worker count is set to 1; efc is
single-threaded. Timings are medians after warm-up runs.

    python3 -m venv /tmp/hcvenv && /tmp/hcvenv/bin/pip install -r bench/requirements.txt
    /tmp/hcvenv/bin/python bench/hcipy_compare.py [--sizes 64 128 256]

Without hcipy (or numpy) it prints a message and exits 0.
"""

import os
import sys

for _var in (
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "BLIS_NUM_THREADS",
    "VECLIB_MAXIMUM_THREADS",
    "NUMEXPR_NUM_THREADS",
    "NUMEXPR_MAX_THREADS",
):
    os.environ[_var] = "1"

try:
    import numpy as np
    import hcipy
    import hcipy._math.fft as _hcipy_fft
except ImportError:
    print("hcipy not installed: pip install -r bench/requirements.txt (skipped)")
    sys.exit(0)

import argparse
import json
import platform
import subprocess
import time
import tomllib
from pathlib import Path

# HCIPy runs FFTs of >= 256x256 samples on every core it may use; one thread here.
_hcipy_fft._CPU_COUNT = 1

ROOT = Path(__file__).resolve().parent.parent
EFC_CMD = ["cargo", "run", "--release", "--quiet", "-p", "efc-wfsc", "--example", "time_optics", "--"]


def median_time(warmup, repeats, f):
    """Medians of the wall time and the process CPU time [s] of `repeats` calls of f."""
    for _ in range(warmup):
        f()
    wall, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        f()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return float(np.median(wall)), float(np.median(cpu))


def command(n_act):
    """The DM command both codes use [m]: u_k = 1 nm sin(0.37 k), k = row n + col."""
    return 1e-9 * np.sin(0.37 * np.arange(n_act * n_act))


def fiber_probes(n_act, act_across, controlled, freq, pairs):
    """efc-wfsc's probes::fiber_probes: unit-peak cosines at the fiber's frequency."""
    c = (np.arange(n_act) - (n_act - 1) / 2) / act_across
    x = np.tile(c, n_act)
    y = np.repeat(c, n_act)
    shapes = []
    for p in range(pairs):
        u = np.zeros(n_act * n_act)
        phi = p * np.pi / pairs
        u[controlled] = np.cos(2 * np.pi * (freq[0] * x[controlled] + freq[1] * y[controlled]) + phi)
        peak = np.abs(u).max()
        shapes.append(u / peak if peak > 0 else u)
    return shapes


class HcipyBench:
    """The configured bench in HCIPy (pupil D = 1, focal planes in units of lambda0 f / D)."""

    def __init__(self, cfg, n):
        opt = cfg["optics"]
        self.lam0 = opt["lambda0_nm"] * 1e-9
        lam0 = self.lam0
        self.n = n
        self.grid = hcipy.make_pupil_grid(n, 1.0)
        self.pupil = hcipy.evaluate_supersampled(hcipy.make_circular_aperture(1.0), self.grid, 8)
        ly = opt["coronagraph"]["lyot"]
        self.lyot = hcipy.Apodizer(
            hcipy.evaluate_supersampled(
                hcipy.make_circular_aperture(ly["diameter"], center=ly.get("offset", [0.0, 0.0])),
                self.grid,
                8,
            )
        )
        d = opt["dm"]
        self.n_act = d["n_act"]
        self.act_across = d["act_across_pupil"]
        pitch = 1.0 / d["act_across_pupil"]
        self.influence = hcipy.make_gaussian_influence_functions(
            self.grid, d["n_act"], pitch, crosstalk=d["coupling"]
        )
        self.dm = hcipy.DeformableMirror(self.influence)
        self.transform = self.influence.transformation_matrix.tocsc()
        v = opt["coronagraph"]["vortex"]
        # HCIPy's own multi-scale sampling (its defaults), not efc's.
        self.vortex = hcipy.VortexCoronagraph(self.grid, v["charge"])
        self.vortex_levels = len(self.vortex.props)
        fib = opt["fibers"][0]
        self.fiber_pos = np.array(fib["position_lam0_d"], dtype=float)
        w = fib["mode_fwhm_lam0_d"] / (2 * np.sqrt(np.log(2)))
        mode = hcipy.make_gaussian_fiber_mode(2 * w * lam0)

        def fiber(pos):
            # efc's window: 64 samples across +-6 waists around the fiber.
            g = hcipy.make_uniform_grid([64, 64], [12 * w * lam0] * 2, center=np.asarray(pos) * lam0)
            return (
                hcipy.FraunhoferPropagator(self.grid, g),
                hcipy.SingleModeFiberInjection(g, mode, position=np.asarray(pos) * lam0),
            )

        self.to_fiber, self.smf = fiber(self.fiber_pos)
        self.to_fiber0, self.smf0 = fiber([0.0, 0.0])
        cam = opt["camera"]
        npx, ppl = cam["n_pixels"], cam["pixels_per_lam0_d"]
        cam_grid = hcipy.make_uniform_grid([npx, npx], [npx / ppl * lam0] * 2, has_center=True)
        self.to_camera = hcipy.FraunhoferPropagator(self.grid, cam_grid)
        self.camera_axis = (npx // 2, npx // 2)
        self.camera_fiber = (npx // 2, npx // 2 + int(round(self.fiber_pos[0] * ppl)))
        ctl = cfg["control"]
        self.control = ctl
        self.controlled = None  # set from efc's list
        self.weights = self.grid.weights
        self.e0 = hcipy.Wavefront(self.pupil.astype(complex), lam0)
        # P0 and the non-coronagraphic peak (flat DM), as efc defines them.
        lyot_flat = self.lyot.forward(self.e0)
        self.p0 = abs(self.fibxel_of(self.smf0.forward(self.to_fiber0.forward(lyot_flat)))) ** 2
        self.peak = self.to_camera.forward(lyot_flat).power.shaped[self.camera_axis]
        self.total_power = float(np.sum(lyot_flat.power))
        self._pupil_mode = None

    @staticmethod
    def fibxel_of(wf):
        # SingleModeFiberInjection returns sum(conj(E) w Psi) = conj(<Psi, E>).
        return np.conj(wf.electric_field[0])

    def set_dm(self, u):
        self.dm.actuators = u

    def pupil_wavefront(self, u):
        self.set_dm(u)
        return self.dm.forward(self.e0)

    def propagate(self, u):
        """DM -> vortex -> Lyot stop -> fiber window -> fibxel."""
        lyot = self.lyot.forward(self.vortex.forward(self.pupil_wavefront(u)))
        return self.fibxel_of(self.smf.forward(self.to_fiber.forward(lyot)))

    def camera_image(self, u):
        lyot = self.lyot.forward(self.vortex.forward(self.pupil_wavefront(u)))
        return self.to_camera.forward(lyot).power

    def pupil_mode(self):
        """The train's adjoint of the fiber mode, in the pupil (HCIPy's backward())."""
        one = hcipy.Wavefront(hcipy.Field(np.ones(1, dtype=complex), self.smf.output_grid), self.lam0)
        wf = self.smf.backward(one)
        wf = self.to_fiber.backward(wf)
        wf = self.lyot.backward(wf)
        return self.vortex.backward(wf).electric_field

    def setup_adjoint(self):
        self._pupil_mode = self.pupil_mode()

    def jacobian_adjoint(self, u):
        """dx/du_k = (4 pi i / lambda) sum conj(m) h_k E w: all actuators [1/m]."""
        e = self.pupil_wavefront(u).electric_field
        y = np.conj(self._pupil_mode) * e * self.weights
        return (4j * np.pi / self.lam0) * (self.transform.T @ y)

    def jacobian_pokes(self, u, step=1e-11):
        """One-sided pokes of the controlled actuators: 1 + len(controlled) propagations."""
        x0 = self.propagate(u)
        jac = np.zeros(len(self.controlled), dtype=complex)
        for j, k in enumerate(self.controlled):
            du = u.copy()
            du[k] += step
            jac[j] = (self.propagate(du) - x0) / step
        return jac

    def iteration(self, u, shapes):
        """One fiber-EFC iteration on the model, as efc-wfsc's engine does it."""
        ctl, probes = self.control, self.control["probes"]
        g = self.jacobian_adjoint(u)[self.controlled]
        gr = np.vstack([g.real, g.imag])
        uu, s, vt = np.linalg.svd(gr, full_matrices=False)
        max_diag = float(np.max(np.sum(gr * gr, axis=0)))
        i0 = abs(self.propagate(u)) ** 2
        unit = [g @ sh[self.controlled] for sh in shapes]
        unit_int = sum(abs(r) ** 2 for r in unit) / len(shapes)
        lo, hi = probes["min_amplitude_nm"] * 1e-9, probes["max_amplitude_nm"] * 1e-9
        if i0 > 0 and unit_int > 0:
            a = float(np.clip(np.sqrt(probes["intensity_ratio"] * i0 / unit_int), lo, hi))
        else:
            a = hi
        z = np.empty(len(shapes))
        h = np.empty((len(shapes), 2))
        for k, sh in enumerate(shapes):
            ip = abs(self.propagate(u + a * sh)) ** 2
            im = abs(self.propagate(u - a * sh)) ** 2
            z[k] = (ip - im) / 4
            h[k] = [(a * unit[k]).real, (a * unit[k]).imag]
        xhat = np.linalg.lstsq(h, z, rcond=1e-12)[0]
        log10reg = ctl["log10reg"][0]
        beta = 10**log10reg * max_diag
        du = -ctl["gain"] * (vt.T @ ((s / (s * s + beta)) * (uu.T @ xhat)))
        new = u.copy()
        new[self.controlled] += du
        lim = ctl["stroke_limit_nm"] * 1e-9
        return np.clip(new, -lim, lim)


def efc_timing(args, n):
    cmd = (args.efc_bin.split() if args.efc_bin else EFC_CMD) + [
        "--config",
        str(args.config),
        "--pupil-samples",
        str(n),
        "--repeats",
        str(args.repeats),
        "--warmup",
        str(args.warmup),
    ]
    out = subprocess.run(cmd, cwd=ROOT, check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def hcipy_run(cfg, n, efc, args):
    b = HcipyBench(cfg, n)
    b.controlled = np.array(efc["controlled"], dtype=int)
    u = command(b.n_act)
    # A second command 1e-9 apart, alternated, so the DM's surface cache never
    # hands back a surface (efc computes the surface every time).
    us = [u, u * (1 + 1e-9)]
    state = {"i": 0}

    def nxt():
        state["i"] ^= 1
        return us[state["i"]]

    w, r = args.warmup, args.repeats
    t = {}
    t["propagation"] = median_time(w, r, lambda: b.propagate(nxt()))
    t["camera_image"] = median_time(w, r, lambda: b.camera_image(nxt()))
    t["adjoint_setup"] = median_time(1, max(3, r // 3), b.setup_adjoint)
    b.setup_adjoint()
    t["jacobian_adjoint"] = median_time(w, r, lambda: b.jacobian_adjoint(nxt()))
    t["jacobian_pokes"] = median_time(0, args.poke_repeats, lambda: b.jacobian_pokes(u))
    freq = b.fiber_pos
    shapes = fiber_probes(b.n_act, b.act_across, b.controlled, freq, cfg["control"]["probes"]["pairs"])
    t["iteration"] = median_time(w, r, lambda: b.iteration(nxt(), shapes))

    # Checks (aberration-free; efc's "check" block is the same bench and command).
    x = b.propagate(u)
    m = b._pupil_mode
    e = b.pupil_wavefront(u).electric_field
    x_adj = np.sum(np.conj(m) * e * b.weights)
    jac_all = b.jacobian_adjoint(u)
    jac_poke = b.jacobian_pokes(u)
    jac_ctl = jac_all[b.controlled]
    img = b.camera_image(u).shaped / b.peak
    flat = b.propagate(np.zeros_like(u))
    after = b.iteration(u, shapes)
    # The influence functions against efc's (separable Gaussians, untruncated).
    c = (np.arange(b.n_act) - (b.n_act - 1) / 2) / b.act_across
    gx = np.exp(np.log(cfg["optics"]["dm"]["coupling"]) * ((b.grid.separated_coords[0][:, None] - c[None, :]) * b.act_across) ** 2)
    h_efc = np.einsum("ik,jl->ijkl", gx, gx).reshape(n * n, b.n_act * b.n_act)  # [y, x] pixel, [row, col] actuator
    h_hc = b.transform.toarray()
    check = {
        "smf_ni": abs(x) ** 2 / b.p0,
        "camera_sum_ni": float(img.sum()),
        "camera_fiber_pixel_ni": float(img[b.camera_fiber]),
        "jacobian_norm_over_sqrt_p0_per_m": float(np.linalg.norm(jac_all) / np.sqrt(b.p0)),
        "jacobian_norm_illuminated_over_sqrt_p0_per_m": float(np.linalg.norm(jac_ctl) / np.sqrt(b.p0)),
        "coupling": b.p0 / b.total_power,
        "flat_floor_smf_ni": abs(flat) ** 2 / b.p0,
        "adjoint_vs_forward_fibxel": float(abs(x_adj - x) / abs(x)),
        "poke_vs_adjoint_jacobian": float(np.linalg.norm(jac_poke - jac_ctl) / np.linalg.norm(jac_ctl)),
        "influence_max_abs_diff": float(np.abs(h_hc - h_efc).max()),
        "iteration_smf_ni": [abs(x) ** 2 / b.p0, abs(b.propagate(after)) ** 2 / b.p0],
    }
    return t, check, b.vortex_levels


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", type=Path, default=ROOT / "config" / "hcst-t.toml")
    ap.add_argument("--sizes", type=int, nargs="+", default=[64, 128, 256])
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--poke-repeats", type=int, default=3)
    ap.add_argument("--tolerance", type=float, default=0.05, help="relative agreement required (default 0.05)")
    ap.add_argument("--efc-bin", help="efc's time_optics binary (default: cargo run --release the example)")
    ap.add_argument("--json", type=Path, help="also write every number to this file")
    args = ap.parse_args()
    cfg = tomllib.loads(args.config.read_text())

    cpu = next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")), platform.processor())
    print(f"machine: {cpu}, {os.cpu_count()} CPUs; Python {platform.python_version()}, numpy {np.__version__}, hcipy {hcipy.__version__}")
    print(f"date: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; load average at start {os.getloadavg()[0]:.2f}")
    print(f"config: {args.config}; one thread each; medians of {args.repeats} runs after {args.warmup} warm-up "
          f"(pokes: {args.poke_repeats} runs)")
    rows = [
        ("propagation to the fiber", "propagation", "propagation"),
        ("fibxel at the floor (efc; HCIPy propagates)", "fibxel_floor", "propagation"),
        ("camera image", "camera_image", "camera_image"),
        ("fibxel Jacobian, HCIPy by pokes", "jacobian", "jacobian_pokes"),
        ("fibxel Jacobian, HCIPy by adjoint", "jacobian", "jacobian_adjoint"),
        ("2-pair fiber-EFC iteration", "iteration", "iteration"),
    ]
    everything = []
    ok = True
    for n in args.sizes:
        efc = efc_timing(args, n)
        t, check, levels = hcipy_run(cfg, n, efc, args)
        v = efc["vortex"]
        print(f"\nN = {n} (lambda0 = {efc['wavelengths_nm'][0]} nm, {efc['dm_actuators']} DM actuators, "
              f"{efc['controlled_actuators']} controlled, {efc['fibers']} fiber at {efc['fiber_lam0_d']} lambda0/D, "
              f"camera {efc['camera_pixels']}^2 px)")
        print(f"  efc vortex: FFT x{v['fft_pad']} + {v['levels']} MFT levels of {v['window_samples']} samples, x{v['level_scaling']}; "
              f"HCIPy vortex: q=1024, scaling_factor=4, window_size=32 (FFT x2 + {levels - 1} MFT levels)")
        print(f"  {'':36} {'efc [ms]':>10} {'HCIPy [ms]':>11} {'HCIPy/efc':>10}   {'CPU: efc':>9} {'HCIPy':>9} {'ratio':>7}")
        for label, ek, hk in rows:
            ew, ec = efc["wall_s"][ek], efc["cpu_s"][ek]
            hw, hc = t[hk]
            print(f"  {label:36} {ew * 1e3:10.3f} {hw * 1e3:11.3f} {hw / ew:10.2f}   {ec * 1e3:9.3f} {hc * 1e3:9.3f} {hc / ec:7.2f}")
        aw, ac = t["adjoint_setup"]
        print(f"  {'(HCIPy adjoint setup, once per bench)':36} {'':10} {aw * 1e3:11.3f} {'':10}   {'':9} {ac * 1e3:9.3f}")
        ec_ = efc["check"]
        print("  physical check (aberration-free bench, u_k = 1 nm sin(0.37 k)):")
        print(f"  {'':36} {'efc':>11} {'HCIPy':>11} {'rel. diff':>10}")
        for key in ("smf_ni", "camera_sum_ni", "camera_fiber_pixel_ni", "jacobian_norm_illuminated_over_sqrt_p0_per_m", "coupling"):
            a_, b_ = ec_[key], check[key]
            rel = abs(b_ - a_) / abs(a_)
            good = rel <= args.tolerance
            ok &= good
            print(f"  {key:36} {a_:11.4e} {b_:11.4e} {rel:10.2%} {'ok' if good else 'FAIL'}")
        print(f"  {'flat_floor_smf_ni (not compared)':36} {ec_['flat_floor_smf_ni']:11.3e} {check['flat_floor_smf_ni']:11.3e}")
        print(f"  HCIPy self-checks: adjoint vs forward fibxel {check['adjoint_vs_forward_fibxel']:.1e}, "
              f"poke vs adjoint Jacobian {check['poke_vs_adjoint_jacobian']:.1e}, "
              f"influence functions vs efc's max |diff| {check['influence_max_abs_diff']:.1e}")
        print(f"  iteration SMF NI before -> after: efc (aberrated model) {efc['iteration_smf_ni'][0]:.2e} -> "
              f"{efc['iteration_smf_ni'][1]:.2e}; HCIPy (aberration-free) {check['iteration_smf_ni'][0]:.2e} -> "
              f"{check['iteration_smf_ni'][1]:.2e}")
        everything.append({"n": n, "efc": efc, "hcipy": {"times": t, "check": check, "vortex_levels": levels}})
        sys.stdout.flush()
    print(f"\nload average at end {os.getloadavg()[0]:.2f}")
    print(f"physical agreement within {args.tolerance:.0%}: {'yes' if ok else 'NO'}")
    if args.json:
        args.json.write_text(json.dumps(everything, indent=1))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
