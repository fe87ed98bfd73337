# The learner: one replica (it holds the replay buffer), a persistent volume for the run
# directory and its checkpoint (a restarted pod resumes from it), and a stable Service the
# workers and clients dial. Probes use the standard gRPC health service.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: crl-runs
  namespace: continuum-rl
spec:
  accessModes: ["ReadWriteOnce"]
  resources:
    requests:
      storage: 10Gi
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: crl-learner
  namespace: continuum-rl
  labels:
    app.kubernetes.io/name: continuum-rl
    app.kubernetes.io/component: learner
spec:
  replicas: 1
  serviceName: crl-learner
  selector:
    matchLabels:
      app.kubernetes.io/name: continuum-rl
      app.kubernetes.io/component: learner
  template:
    metadata:
      labels:
        app.kubernetes.io/name: continuum-rl
        app.kubernetes.io/component: learner
    spec:
      # SIGTERM makes the learner checkpoint before it exits.
      terminationGracePeriodSeconds: 60
      containers:
        - name: learner
          image: continuum-rl-learner:latest
          imagePullPolicy: IfNotPresent
          args:
            - --config=/etc/crl-run/train.toml
            - --run-dir=/runs/current
            - --listen=0.0.0.0:50051
            - --metrics-listen=0.0.0.0:9464
          ports:
            - name: grpc
              containerPort: 50051
            - name: metrics
              containerPort: 9464
          readinessProbe:
            grpc:
              port: 50051
              service: continuum_rl.v1.Learner
            periodSeconds: 5
          livenessProbe:
            grpc:
              port: 50051
              service: continuum_rl.v1.Learner
            initialDelaySeconds: 10
            periodSeconds: 10
            failureThreshold: 6
          resources:
            requests:
              cpu: "1"
              memory: 2Gi
          volumeMounts:
            - name: runs
              mountPath: /runs
            - name: config
              mountPath: /etc/crl-run
              readOnly: true
      volumes:
        - name: runs
          persistentVolumeClaim:
            claimName: crl-runs
        - name: config
          configMap:
            name: crl-config
---
apiVersion: v1
kind: Service
metadata:
  name: crl-learner
  namespace: continuum-rl
  labels:
    app.kubernetes.io/name: continuum-rl
    app.kubernetes.io/component: learner
spec:
  selector:
    app.kubernetes.io/name: continuum-rl
    app.kubernetes.io/component: learner
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
    - name: metrics
      port: 9464
      targetPort: metrics
