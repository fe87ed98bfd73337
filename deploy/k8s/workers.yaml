# Rollout workers: stateless, scaled with
#   kubectl -n continuum-rl scale deployment/crl-rollout-worker --replicas=8
# They dial the learner's Service and reconnect on their own when it restarts.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: crl-rollout-worker
  namespace: continuum-rl
  labels:
    app.kubernetes.io/name: continuum-rl
    app.kubernetes.io/component: rollout-worker
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: continuum-rl
      app.kubernetes.io/component: rollout-worker
  template:
    metadata:
      labels:
        app.kubernetes.io/name: continuum-rl
        app.kubernetes.io/component: rollout-worker
    spec:
      containers:
        - name: rollout-worker
          image: continuum-rl-worker:latest
          imagePullPolicy: IfNotPresent
          args:
            - --learner=http://crl-learner.continuum-rl.svc:50051
          resources:
            requests:
              cpu: "1"
              memory: 256Mi
