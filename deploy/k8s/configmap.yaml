# The training configuration the learner reads (/etc/crl-run/train.toml). This is
# deploy/configs/easy.toml; for another scenario put deploy/configs/<scenario>.toml here, or
#   kubectl -n continuum-rl create configmap crl-config --from-file=train.toml=deploy/configs/medium.toml \
#     --dry-run=client -o yaml | kubectl apply -f -
apiVersion: v1
kind: ConfigMap
metadata:
  name: crl-config
  namespace: continuum-rl
data:
  train.toml: |
    scenario = "easy"
    learner = "dagger"
    [env]
    observation = "kinematic"
    [worker]
    num_envs = 8
    demonstrator = "oracle"
    label_actions = true
    demo_steps = 10000
    [worker.oracle]
    grid_step = 0.2
    goal_radius = 0.01
    node_margin = 0.01
    horizon = 8
    follow_learner = 1
    [worker.noise]
    kind = "gaussian"
    sigma = 0.1
    [schedule]
    total_env_steps = 150000
    eval_every_env_steps = 15000
    checkpoint_every = 5000
