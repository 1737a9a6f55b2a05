#!/usr/bin/env python3
"""Holding the null on a drifting bench (issue 17, item 4): `efcctl simulate
--maintain` over seeds, summarised for RESULTS.md.

For each seed s (the loop's noise and gain errors, and the drift's walk):
an EKF dig of DIG iterations on the static bench of the configuration
(default config/hcst-t.toml, its [plant] without vortex leakage and the
other polarization, which a one-polarization model cannot null), then

* the static floor F: the SMF NI the EKF hold (one probe an iteration) keeps
  with [plant.drift] off, geometric mean over M maintenance iterations;
* open: the drift with no control for 20 iterations (NI after 20 over the
  dig's last, and over F);
* each hold (EKF with 1 probe, EKF with a pair, EKF with pair differences
  as `[control.hold]` below, pairwise) for M iterations under the drift: the
  geometric mean of its SMF NI over F, the fraction of iterations at most
  3 F, the DM states per iteration, and the hold's own static floor (the
  same hold with the drift off) and the held NI over it.

The pair-difference hold: `[control.hold]` pair_differences = true,
unprobed = false, min_amplitude_nm = 1.0, actuator_sigma_m = 0.0, with
`--hold-probes 2` (one pair an iteration) and 4 (both pairs).

Usage: python3 bench/drift_hold.py [--efcctl PATH] [--config FILE]
       [--seeds 8] [--dig 60] [--maintain 200] ZSTEP:FSTEP ...
with ZSTEP the rms step per Zernike mode (Noll 2-11) [nm] and FSTEP the
fiber's rms step per axis [lambda0/D].
"""
import argparse, math, os, re, subprocess, sys, tempfile

def gm(v):
    return math.exp(sum(math.log(x) for x in v) / len(v))

def main():
    ap = argparse.ArgumentParser()
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    ap.add_argument('--efcctl', default=os.path.join(root, 'target/release/efcctl'))
    ap.add_argument('--config', default=os.path.join(root, 'config/hcst-t.toml'))
    ap.add_argument('--seeds', type=int, default=8)
    ap.add_argument('--dig', type=int, default=60)
    ap.add_argument('--maintain', type=int, default=200)
    ap.add_argument('drifts', nargs='+')
    a = ap.parse_args()
    base = open(a.config).read()
    # The shipped [plant.drift] block is commented out: uncomment it with the steps.
    block = re.compile(r'^# \[plant\.drift\]\n(# .*\n)*', re.M)
    if not block.search(base):
        sys.exit('no commented [plant.drift] block in ' + a.config)
    tmp = tempfile.mkdtemp(prefix='drift_hold.')

    pd_table = ('\n[control.hold]\npair_differences = true\nunprobed = false\n'
                'min_amplitude_nm = 1.0\nactuator_sigma_m = 0.0\n')

    def cfg(z, f, seed, table=''):
        # Without the lab's two limits (vortex leakage, the other
        # polarization): the maintenance loop's model knows one polarization,
        # with which the shipped limits floor the loop at ~7e-7.
        s = re.sub(r'^(vortex_leakage|opposite_polarization) = .*$', r'\1 = 0.0', base, flags=re.M)
        if z > 0 or f > 0:
            s = block.sub(f'[plant.drift]\nseed = {seed}\nzernike_modes = [2, 3, 4, 5, 6, 7, 8, 9, 10, 11]\n'
                          f'zernike_step_nm = {z}\nfiber_step_lam0_d = {f}\n', s)
        s += table
        p = os.path.join(tmp, f'c_{z}_{f}_{seed}_{len(table)}.toml')
        open(p, 'w').write(s)
        return p

    def run(z, f, seed, m, hold, probes=1, table=''):
        out = os.path.join(tmp, f'r_{z}_{f}_{seed}_{m}_{hold}_{probes}_{len(table)}')
        r = subprocess.run([a.efcctl, 'simulate', '--config', cfg(z, f, seed, table), '--estimator', 'ekf',
                            '--iterations', str(a.dig), '--seed', str(seed), '--maintain', str(m),
                            '--hold', hold, '--hold-probes', str(probes), '--out', out],
                           capture_output=True, text=True)
        if r.returncode:
            sys.exit(r.stderr)
        rows = [l.split(',') for l in open(os.path.join(out, 'maintain.csv')).read().split('\n')[1:] if l]
        return [(float(x[1]), int(x[2])) for x in rows]

    holds = [('EKF, 1 probe', 'ekf', 1, ''), ('EKF, 1 pair', 'ekf', 2, ''),
             ('EKF, 1 pair difference', 'ekf', 2, pd_table),
             ('EKF, 2 pair differences', 'ekf', 4, pd_table), ('pairwise', 'pairwise', 1, '')]
    floors = {s: gm([r[0] for r in run(0, 0, s, a.maintain, 'ekf', 1)[1:]]) for s in range(1, a.seeds + 1)}
    print(f'static floor F (EKF hold, no drift), geometric mean over seeds: {gm(list(floors.values())):.2e}')
    for d in a.drifts:
        z, f = map(float, d.split(':'))
        o_dig, o_f, growth = [], [], []
        for s in range(1, a.seeds + 1):
            o = run(z, f, s, 20, 'open')
            o_dig.append(o[20][0] / o[0][0])
            o_f.append(o[20][0] / floors[s])
            growth.append((o[20][0] - o[0][0]) / 20)
        med = sorted(o_dig)[len(o_dig) // 2]
        # A random walk of the field: E NI_k = NI_0 + k Q, so the mean
        # growth per step is the drift's Q = E|dx|^2 per step [NI].
        print(f'drift {z} nm/mode, {f} lam0/D per step: open 20 iterations NI/NI_dig gm {gm(o_dig):.1f} '
              f'(median {med:.1f}), NI/F gm {gm(o_f):.1f}, mean growth per step '
              f'(NI_20 - NI_dig)/20 {sum(growth) / len(growth):.2e}')
        for name, hold, probes, table in holds:
            ratio, within, states, own, over_own, mean = [], [], [], [], [], []
            for s in range(1, a.seeds + 1):
                rows = run(z, f, s, a.maintain, hold, probes, table)
                ni = [r[0] for r in rows[1:]]
                ratio.append(gm(ni) / floors[s])
                mean.append(sum(ni) / len(ni))
                within.append(sum(v <= 3 * floors[s] for v in ni) / len(ni))
                states.append(sum(r[1] for r in rows) / a.maintain)
                own.append(gm([r[0] for r in run(0, 0, s, a.maintain, hold, probes, table)[1:]]))
                over_own.append(gm(ni) / own[-1])
            print(f'  {name}: NI/F gm {gm(ratio):.2f} (worst seed {max(ratio):.2f}), '
                  f'iterations within 3 F {sum(within) / len(within):.2f}, DM states/iteration '
                  f'{sum(states) / len(states):.2f}, mean NI {sum(mean) / len(mean):.2e}; '
                  f'own static floor {gm(own):.2e}, '
                  f'NI over it {gm(over_own):.1f}', flush=True)

main()
