#!/usr/bin/env python3
"""Who closed the gap in each collision of a policy on a moving scenario (session 27).

For each given episode seed it replays the episode with `crl trace` (the policy's curvatures per
step), puts the tip there by the spec's forward kinematics (checked against `crl fk`), moves the
obstacles of `crl episode` at their velocities with the box reflection, and splits the change of
the distance between the tip and the obstacle it hit over the last W = 10 steps (0.5 s) into
the robot's share (the tip moving, that obstacle held where it was W steps before) and the
obstacle's share (the obstacle moving, the tip held). The curvatures come rounded to 4 decimals,
so the final distances read within about 0.1 mm of d_col = 25 mm.

  python3 collision_share.py RUN_DIR SCENARIO SEED,SEED,...

RUN_DIR holds `actor.safetensors` and `config.toml` (its `worker.oracle` labels the trace; the
split does not use the labels). Run it from the repository root with target/release/crl built.
"""
import json, math, subprocess, sys
CRL='target/release/crl'
def fk(q, l=0.1):
    x=y=0.0; th=math.pi/2
    for k in q:
        if abs(k)<1e-12: x+=l*math.cos(th); y+=l*math.sin(th)
        else: x+=(math.sin(th+k*l)-math.sin(th))/k; y+=(-math.cos(th+k*l)+math.cos(th))/k
        th+=k*l
    return -x,y
B=[[-0.25,0.35],[-0.2,0.4]]
def obs_at(p,v,t,dt=0.05):
    p=list(p); v=list(v)
    for _ in range(t):
        for i in range(2):
            p[i]+=v[i]*dt
            lo,hi=B[i]
            if p[i]<lo: p[i]=2*lo-p[i]; v[i]=-v[i]
            if p[i]>hi: p[i]=2*hi-p[i]; v[i]=-v[i]
    return p,v
run, scen, seeds = sys.argv[1], sys.argv[2], [int(s) for s in sys.argv[3].split(',')]
W=10
rows=[]
for seed in seeds:
    tr=subprocess.run([CRL,'trace','--run',run,'--seed',str(seed),'--scenario',scen],capture_output=True,text=True).stdout.strip().splitlines()[1:]
    qs=[[float(x) for x in r.split(',')[3:6]] for r in tr]
    ep=json.loads(subprocess.run([CRL,'episode','--scenario',scen,'--seed',str(seed)],capture_output=True,text=True).stdout)
    T=len(qs)  # q after step t is qs[t]; obstacles have moved t+1 steps at that point
    tips=[fk(q) for q in qs]
    # the obstacle hit: nearest at the last state
    def d(i,t):
        p,_=obs_at(ep['obstacles'][i],ep['velocities'][i],t+1); return math.dist(tips[t],p)
    j=min(range(len(ep['obstacles'])),key=lambda i:d(i,T-1))
    t0=max(0,T-1-W)
    p0,_=obs_at(ep['obstacles'][j],ep['velocities'][j],t0+1); p1,_=obs_at(ep['obstacles'][j],ep['velocities'][j],T)
    # distance change split: robot moves with obstacle fixed, obstacle moves with robot fixed
    total=math.dist(tips[T-1],p1)-math.dist(tips[t0],p0)
    robot=math.dist(tips[T-1],p0)-math.dist(tips[t0],p0)
    obst=math.dist(tips[t0],p1)-math.dist(tips[t0],p0)
    robot_path=sum(math.dist(tips[t],tips[t+1]) for t in range(t0,T-1))
    rows.append((seed,T,j,round(d(j,T-1)*1000,2),round(total*1000,2),round(robot*1000,2),round(obst*1000,2),round(robot_path*1000,2)))
print('seed steps obst dist_mm closing_mm robot_share_mm obstacle_share_mm robot_path_mm (last %d steps)'%W)
for r in rows: print(*r)
n=len(rows); ob=sum(1 for r in rows if r[6]<r[5]); print('episodes',n,'obstacle closes more than the robot:',ob)
