"""Query a running continuum-rl learner over gRPC from Python, with code generated from proto/.

    python3 -m pip install grpcio grpcio-tools
    python3 examples/query_learner.py 127.0.0.1:50051

Generates the client stubs from `proto/continuum_rl/v1/learner.proto` into a temporary folder
(grpcio-tools' protoc), then calls Status, GetPolicy and Act (with an observation of zeros, and
with a task given as curvatures, goal and obstacles, alone and behind the safety shield) and
prints one JSON object. Exits non-zero if any answer breaks the contract (an action outside
[-1, 1], a wrong count). A learner that requires tokens gets the reader token from the CRL_TOKEN
variable as `authorization: Bearer`.
"""
import importlib
import json
import os
import re
import pathlib
import sys
import tempfile

import grpc
from grpc_tools import protoc

ROOT = pathlib.Path(__file__).resolve().parent.parent
PROTO = "continuum_rl/v1/learner.proto"


def generated_modules():
    out = tempfile.mkdtemp(prefix="crl-proto-")
    code = protoc.main(["protoc", f"-I{ROOT / 'proto'}", f"--python_out={out}", f"--grpc_python_out={out}", PROTO])
    if code != 0:
        sys.exit(f"protoc failed on {PROTO} ({code})")
    sys.path.insert(0, out)
    return importlib.import_module("continuum_rl.v1.learner_pb2"), importlib.import_module("continuum_rl.v1.learner_pb2_grpc")


def obstacle_count(layout):
    """One distance entry `d_i` (or `(d_i-d_col)/L`) per obstacle in every preset."""
    return sum(1 for f in layout if re.match(r"^\(?d_\d+", f))


class AuthInterceptor(grpc.UnaryUnaryClientInterceptor):
    """Adds the bearer token to every unary call."""

    def __init__(self, token):
        self.metadata = (("authorization", f"Bearer {token}"),)

    def intercept_unary_unary(self, continuation, details, request):
        details = details._replace(metadata=tuple(details.metadata or ()) + self.metadata)
        return continuation(details, request)


def main():
    address = sys.argv[1] if len(sys.argv) > 1 else "127.0.0.1:50051"
    pb, rpc = generated_modules()
    token = os.environ.get("CRL_TOKEN", "").strip()
    with grpc.insecure_channel(address) as channel:
        if token:
            auth = AuthInterceptor(token)
            channel = grpc.intercept_channel(channel, auth)
        stub = rpc.LearnerStub(channel)
        status = stub.Status(pb.StatusRequest(), timeout=10)
        policy = stub.GetPolicy(pb.GetPolicyRequest(), timeout=10)
        obs = pb.Observations(rows=1, values=[0.0] * policy.obs_dim)
        by_obs = stub.Act(pb.ActRequest(observations=obs), timeout=10)
        task = pb.Task(curvatures=[1.0, 2.0, 3.0], goal_x=0.1, goal_y=0.2,
                       obstacles=[pb.Obstacle(x=0.3, y=0.3)] * obstacle_count(policy.observation_layout))
        try:
            by_task = stub.Act(pb.ActRequest(task=task), timeout=10)
            task_actions = list(by_task.actions)
            # The same task behind the one-step safety shield, keeping 1 mm beyond contact.
            shielded = stub.Act(pb.ActRequest(task=task, shield_margin=0.001), timeout=10)
            task_shield = pb.ShieldVerdict.Name(shielded.shield)
        except grpc.RpcError as e:  # a scenario whose layout names no d_i fields
            task_actions = task_shield = f"{e.code().name}: {e.details()}"
        try:
            stub.Act(pb.ActRequest(observations=pb.Observations(rows=1, values=[0.0])), timeout=10)
            bad = "accepted"
        except grpc.RpcError as e:
            bad = e.code().name
    actions = list(by_obs.actions)
    report = {
        "scenario": status.scenario,
        "training": status.training,
        "updates": status.updates,
        "policy_version": policy.version,
        "obs_dim": policy.obs_dim,
        "policy_bytes": len(policy.safetensors),
        "action": actions,
        "task_action": task_actions,
        "task_shield": task_shield,
        "wrong_size_act": bad,
    }
    print(json.dumps(report))
    if len(actions) != 3 or any(abs(a) > 1.0 for a in actions):
        sys.exit(f"actions out of contract: {actions}")
    if bad != "INVALID_ARGUMENT":
        sys.exit(f"a wrong-size observation got {bad}, expected INVALID_ARGUMENT")


if __name__ == "__main__":
    main()
