# Training on a cluster: one learner, N rollout workers.
#
#   deploy/build.sh                                   # images (and the base image when missing)
#   SCENARIO=medium docker-compose -f deploy/docker-compose.yml up -d --scale rollout-worker=4
#
# `docker compose` (v2) reads the same file. SCENARIO (easy, medium, hard, mixed for one policy
# across all three, or smoke for a quick check) picks deploy/configs/$SCENARIO.toml and the run
# directory /runs/$SCENARIO on the `runs` volume; the workers train whatever the learner trains
# (with `mixed`, each worker one of its scenarios, picked by the worker's id); the learner resumes from the
# checkpoint there when it restarts, and the workers reconnect on their own. Set WORKER_TOKEN
# and READER_TOKEN to require bearer tokens (workers get the worker one; `crl query` then needs
# `CRL_TOKEN=$READER_TOKEN`); unset, the learner is open to anyone who reaches its port.
version: "3.8"

services:
  learner:
    image: continuum-rl-learner:${TAG:-latest}
    command:
      - --config=/etc/crl/${SCENARIO:-easy}.toml
      - --run-dir=/runs/${SCENARIO:-easy}
      - --listen=0.0.0.0:50051
      - --metrics-listen=0.0.0.0:9464
    ports:
      - "${LEARNER_PORT:-50051}:50051"
      - "${METRICS_PORT:-9464}:9464"
    environment:
      CRL_WORKER_TOKEN: ${WORKER_TOKEN:-}
      CRL_READER_TOKEN: ${READER_TOKEN:-}
    volumes:
      - runs:/runs
    healthcheck:
      test: ["CMD", "crl", "query", "--learner", "http://127.0.0.1:50051", "health"]
      interval: 5s
      timeout: 4s
      retries: 3
      start_period: 10s
    # SIGTERM makes the learner checkpoint and exit; give it time to write.
    stop_grace_period: 60s
    restart: unless-stopped

  rollout-worker:
    image: continuum-rl-worker:${TAG:-latest}
    command:
      - --learner=http://learner:50051
    environment:
      CRL_TOKEN: ${WORKER_TOKEN:-}
    depends_on:
      - learner
    restart: unless-stopped

volumes:
  runs:
