#!/usr/bin/env python3
"""Who closed the gap in each collision of a policy on a moving scenario (sessions 27 and 28).

For each given episode seed it replays the episode with `crl trace`, which prints the tip and
every obstacle at each state as the simulator has them, the last row being the collision. It
splits the change of the distance between the tip and the obstacle it hit over the last W = 10
steps (0.5 s) into the robot's share (the tip moving, that obstacle held where it was W steps
before) and the obstacle's share (the obstacle moving, the tip held).

  python3 collision_share.py RUN_DIR SCENARIO SEED,SEED,...

RUN_DIR holds `actor.safetensors` and `config.toml` (its `worker.oracle` labels the trace; the
split does not use the labels). Run it from the repository root with target/release/crl built.

Session 27's outputs came from an earlier version that put the tip there by its own forward
kinematics of the trace's curvatures, which stopped one state short of the collision (session
28, docs/moving-obstacles.md).
"""
import csv, math, subprocess, sys
CRL = 'target/release/crl'
W = 10
run, scen, seeds = sys.argv[1], sys.argv[2], [int(s) for s in sys.argv[3].split(',')]
rows = []
for seed in seeds:
    out = subprocess.run([CRL, 'trace', '--run', run, '--seed', str(seed), '--scenario', scen],
                         capture_output=True, text=True, check=True).stdout
    states = list(csv.DictReader(out.splitlines()))
    T = len(states) - 1  # steps; states[T] is where the episode ended
    tip = [(float(s['tip_x']), float(s['tip_y'])) for s in states]
    n = sum(1 for k in states[0] if k.startswith('obstacle') and k.endswith('_x'))
    obs = lambda i, t: (float(states[t][f'obstacle{i}_x']), float(states[t][f'obstacle{i}_y']))
    j = min(range(1, n + 1), key=lambda i: math.dist(tip[T], obs(i, T)))
    t0 = max(0, T - W)
    p0, p1 = obs(j, t0), obs(j, T)
    total = math.dist(tip[T], p1) - math.dist(tip[t0], p0)
    robot = math.dist(tip[T], p0) - math.dist(tip[t0], p0)
    obst = math.dist(tip[t0], p1) - math.dist(tip[t0], p0)
    robot_path = sum(math.dist(tip[t], tip[t + 1]) for t in range(t0, T))
    rows.append((seed, T, j - 1, round(math.dist(tip[T], p1) * 1000, 2), round(total * 1000, 2),
                 round(robot * 1000, 2), round(obst * 1000, 2), round(robot_path * 1000, 2)))
print('seed steps obst dist_mm closing_mm robot_share_mm obstacle_share_mm robot_path_mm (last %d steps)' % W)
for r in rows:
    print(*r)
n = len(rows)
ob = sum(1 for r in rows if r[6] < r[5])
print('episodes', n, 'obstacle closes more than the robot:', ob)
