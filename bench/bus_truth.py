#!/usr/bin/env python3
"""The simulated bench's true SMF NI of bus runs (issue 17, item 3).

Over the bus the loop's SMF NI (`iterations.csv`, `loop/status`) is what the
photodiode measured: near 1e-8 it is mostly the reading's noise (1e9 e- at
P0 with the shipped [plant.photodiode]: 100 e- dark and 10 e- read noise
make sigma ~ 1.7e-8). The plant publishes the truth of every DM state on
`sim/state` (its fiber powers relative to P0), and `efcctl run` records it.
This script runs `efcctl demo` with each configuration RUNS times and reads,
from each run's bus.efcrec, the true SMF NI of every iteration's unprobed
DM state beside the measured one (the recording is read by the efc Python
package of this tree, python/, which needs numpy).

Usage: python3 bench/bus_truth.py [--efcctl PATH] [--runs 3]
       [--iterations 20] [--from 10] CONFIG ...
Prints, per configuration and run, the true NI at a few iterations, the
median (and geometric mean) true and the median measured NI of iterations
FROM..ITERATIONS, and the DM states of the run.
"""
import argparse, os, statistics, subprocess, sys, tempfile

# The efc Python package of this tree (python/; its dependency: numpy).
sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                                'python', 'src'))
import efc.recording, efc.truth

def truth_by_iteration(path):
    """{iteration: (true SMF NI, request seq)} of the unprobed readings of the
    recording at `path` (the last attempt of a retried iteration), read by
    the efc package (`efc.truth`; `efc-rec truth FILE` prints the same)."""
    t = efc.truth.truth_by_iteration(efc.recording.read_recording(path))
    return {i: (x.true_ni, x.req_seq) for i, x in t.items()}

def measured(csv_path):
    rows = open(csv_path).read().splitlines()
    head = rows[0].split(',')
    i, ni, st = head.index('iteration'), head.index('smf_ni'), head.index('dm_states')
    m, states = {}, 0
    for r in rows[1:]:
        f = r.split(',')
        m[int(f[i])] = float(f[ni])
        states = int(f[st])
    return m, states

def main():
    ap = argparse.ArgumentParser()
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    ap.add_argument('--efcctl', default=os.path.join(root, 'target/release/efcctl'))
    ap.add_argument('--runs', type=int, default=3)
    ap.add_argument('--iterations', type=int, default=20)
    ap.add_argument('--from', dest='first', type=int, default=10)
    ap.add_argument('configs', nargs='+')
    a = ap.parse_args()
    for cfg in a.configs:
        for r in range(a.runs):
            with tempfile.TemporaryDirectory() as d:
                out = os.path.join(d, 'run')
                # `efcctl demo` exits 1 when the loop gains less than 100x
                # (unpolarized light with a one-polarization model): its run
                # directory is still written.
                run = subprocess.run([a.efcctl, 'demo', '--config', cfg, '--iterations',
                                      str(a.iterations), '--out', out],
                                     capture_output=True, text=True)
                if not os.path.exists(os.path.join(out, 'iterations.csv')):
                    sys.exit(f'{cfg}: efcctl demo wrote no run directory:\n{run.stderr}')
                t = truth_by_iteration(os.path.join(out, 'bus.efcrec'))
                m, states = measured(os.path.join(out, 'iterations.csv'))
            its = [i for i in range(a.first, a.iterations + 1) if i in t]
            if not its:
                sys.exit(f'{cfg}: no iteration from {a.first} on in the recording:\n{run.stderr}')
            true_med = statistics.median(t[i][0] for i in its)
            true_gm = statistics.geometric_mean(t[i][0] for i in its)
            meas_med = statistics.median(m[i] for i in its if i in m)
            step = max(1, a.iterations // 4)
            marks = ' '.join(f'{i}:{t[i][0]:.2e}' for i in (0, 5, *range(step, a.iterations + 1, step)) if i in t)
            print(f'{os.path.basename(cfg)} run {r + 1}: true {marks}; '
                  f'median {a.first}-{a.iterations}: true {true_med:.2e} '
                  f'(geometric mean {true_gm:.2e}) '
                  f'(min {min(t[i][0] for i in its):.2e}, max {max(t[i][0] for i in its):.2e}), '
                  f'measured {meas_med:.2e}; {states} DM states', flush=True)

if __name__ == '__main__':
    main()
