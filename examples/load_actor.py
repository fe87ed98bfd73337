"""Load an actor exported by `crl train` with nothing but safetensors and numpy, and run it.

    python3 examples/load_actor.py runs/<run>/actor.safetensors [--obs 0.1,0.2,...]

Prints the metadata (network shape, observation layout and field names, the order of the
obstacle slots, training scenario) and the action for one observation (zeros unless --obs is
given). With `obstacle_order` "nearest-first", slot 1 holds the obstacle nearest the tip (the
backbone with body collision), slot 2 the next, and so on. The forward pass is the paper's
eq. 24: hidden layers `act(W x + b)` (ReLU, leaky ReLU 0.01 or tanh, per `spec.activation`),
then `tanh(W x + b)`. A multiple-choice actor (`ddpg.action_heads = K`, last layer `4K` wide)
gives K candidate actions of 3, then K scores; it acts with the highest-scoring candidate.
"""
import argparse
import json

import numpy as np
from safetensors import safe_open
from safetensors.numpy import load_file


def actor_forward(tensors, spec, obs):
    act = {"relu": lambda x: np.maximum(x, 0.0),
           "leaky-relu": lambda x: np.where(x > 0, x, 0.01 * x),
           "tanh": np.tanh}[spec["activation"]]
    layers = len(spec["hidden"]) + 1
    h = np.asarray(obs, dtype=np.float32)
    for i in range(layers):
        h = tensors[f"actor.l{i}.weight"] @ h + tensors[f"actor.l{i}.bias"]
        h = act(h) if i < layers - 1 else np.tanh(h)
    if spec["out_dim"] == 3:
        return h
    heads = spec["out_dim"] // 4
    k = int(np.argmax(h[3 * heads:]))
    return h[3 * k:3 * k + 3]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("path")
    ap.add_argument("--obs", help="comma-separated observation")
    args = ap.parse_args()
    tensors = load_file(args.path)
    with safe_open(args.path, "np") as f:
        meta = f.metadata()
    spec = json.loads(meta["spec"])
    fields = json.loads(meta["observation_fields"])
    obs = [float(v) for v in args.obs.split(",")] if args.obs else [0.0] * spec["in_dim"]
    if len(obs) != spec["in_dim"]:
        raise SystemExit(f"observation has {len(obs)} values, the actor expects {spec['in_dim']}: {fields}")
    print(json.dumps({"format": meta["format"], "scenario": meta["scenario"], "version": int(meta["version"]),
                      "spec": spec, "observation_fields": fields,
                      "obstacle_order": json.loads(meta["observation"]).get("order", "scenario"),
                      "action": [float(a) for a in actor_forward(tensors, spec, obs)]}))


if __name__ == "__main__":
    main()
