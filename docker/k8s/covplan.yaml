# covplan on Kubernetes: three replicas sharing one PostgreSQL (yours: a managed database or an
# operator's; this file does not run one). Fill in the two secrets, then
#
#   kubectl create namespace covplan
#   kubectl -n covplan apply -f docker/k8s/covplan.yaml
#
# The image is the one docker/Dockerfile builds (push it to your registry and set `image:` below).
apiVersion: v1
kind: Secret
metadata:
  name: covplan
type: Opaque
stringData:
  # Clients send it as `Authorization: Bearer ...`; at least 16 characters.
  token: "replace-with-a-long-random-token"
  # The store, with its password (or leave it out of the URL and set `postgres-password`).
  store: "postgres://covplan@postgres.example.internal:5432/covplan"
  postgres-password: "replace-with-the-database-password"
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: covplan
  labels: { app: covplan }
spec:
  replicas: 3
  selector:
    matchLabels: { app: covplan }
  # One replica at a time: the others hold its missions and jobs while it restarts.
  strategy:
    type: RollingUpdate
    rollingUpdate: { maxUnavailable: 1, maxSurge: 1 }
  template:
    metadata:
      labels: { app: covplan }
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
      # SIGTERM: stop accepting, finish in-flight calls, end streams (the service's own drain is 10 s).
      terminationGracePeriodSeconds: 20
      containers:
        - name: covplan
          image: covplan:latest
          args: ["serve"]
          ports:
            - { name: grpc, containerPort: 8080 }
          env:
            - { name: COVPLAN_LOG_FORMAT, value: json }
            - { name: COVPLAN_AUTH_TOKEN_FILE, value: /run/secrets/covplan/token }
            - { name: COVPLAN_STORE_PASSWORD_FILE, value: /run/secrets/covplan/postgres-password }
            - name: COVPLAN_STORE
              valueFrom:
                secretKeyRef: { name: covplan, key: store }
          volumeMounts:
            - { name: secrets, mountPath: /run/secrets/covplan, readOnly: true }
          # Ready: models loaded and the store answering (503 while PostgreSQL is unreachable, so the
          # Service sends calls elsewhere); alive: the process answers at all.
          readinessProbe:
            httpGet: { path: /readyz, port: grpc }
            periodSeconds: 5
            failureThreshold: 2
          livenessProbe:
            httpGet: { path: /healthz, port: grpc }
            periodSeconds: 10
            failureThreshold: 3
          startupProbe:
            httpGet: { path: /healthz, port: grpc }
            periodSeconds: 1
            failureThreshold: 60
          resources:
            requests: { cpu: "1", memory: 512Mi }
            limits: { memory: 2Gi }
      volumes:
        - name: secrets
          secret:
            secretName: covplan
            items:
              - { key: token, path: token }
              - { key: postgres-password, path: postgres-password }
---
# One port for gRPC and REST. gRPC clients on one long HTTP/2 connection stick to one pod behind a
# plain Service: put a gRPC-aware proxy or mesh in front (the appProtocol tells ones that read it), or
# use a headless Service with client-side balancing.
apiVersion: v1
kind: Service
metadata:
  name: covplan
spec:
  selector: { app: covplan }
  ports:
    - { name: grpc, port: 8080, targetPort: grpc, appProtocol: kubernetes.io/h2c }
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: covplan
spec:
  minAvailable: 2
  selector:
    matchLabels: { app: covplan }
