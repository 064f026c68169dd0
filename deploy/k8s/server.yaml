# The HTTP server over the shared runs volume: it serves every checkpoint there and loads new or
# changed ones while it runs (the training pods' checkpoints appear without a restart). Ready once
# models are loaded and the renderer is up; SIGTERM drains requests in flight.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: shapepose-server
spec:
  # Two at least, spread over nodes: a node's drain or loss leaves one serving (see pdb.yaml);
  # hpa.yaml adds more under load.
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: shapepose-server
  template:
    metadata:
      labels:
        app.kubernetes.io/name: shapepose-server
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8080"
        prometheus.io/path: /metrics
    spec:
      # The server needs no Kubernetes API access.
      automountServiceAccountToken: false
      # Longer than the server's drain deadline (--drain-timeout 65 s) plus the pre-stop pause:
      # a rollout lets every request in flight finish, and a client that never finishes its
      # headers is dropped at the deadline, before the kubelet's SIGKILL.
      terminationGracePeriodSeconds: 75
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: shapepose-server
      containers:
        - name: server
          image: shapepose
          # A locally built or preloaded image; set a registry and tag in kustomization.yaml.
          imagePullPolicy: IfNotPresent
          args:
            - serve
            - --runs
            - /runs
            - --addr
            - 0.0.0.0:8080
            - --log-format
            - json
            - --drain-timeout
            - "65"
          env:
            # The root filesystem is read-only: Mesa's runtime folder and shader cache live on
            # the emptyDir at /tmp (the binary creates the runtime folder, mode 0700).
            - name: XDG_RUNTIME_DIR
              value: /tmp/runtime
            - name: XDG_CACHE_HOME
              value: /tmp/cache
          ports:
            - name: http
              containerPort: 8080
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            privileged: false
            capabilities:
              drop: ["ALL"]
          lifecycle:
            # Endpoints drop the pod before it stops accepting: no connection is refused.
            preStop:
              exec:
                command: ["sleep", "5"]
          # Each probe answers in under 10 ms when healthy; 2 s allows for a busy pod on two
          # cores without hiding a hung one (three misses: 30 s to a restart).
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 2
            failureThreshold: 3
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 2
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 60
          # Measured by `shapepose bench attack` with the twelve shipped models (docs/service.md,
          # "Service under attack"): about 0.5 GiB idle, under 1 GiB through the floods.
          resources:
            requests:
              cpu: "2"
              memory: 1Gi
            limits:
              memory: 2Gi
          volumeMounts:
            - name: runs
              mountPath: /runs
              readOnly: true
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: runs
          persistentVolumeClaim:
            claimName: shapepose-runs
        - name: tmp
          emptyDir:
            sizeLimit: 256Mi
---
apiVersion: v1
kind: Service
metadata:
  name: shapepose-server
  annotations:
    prometheus.io/scrape: "true"
    prometheus.io/port: "8080"
spec:
  selector:
    app.kubernetes.io/name: shapepose-server
  ports:
    - name: http
      port: 80
      targetPort: http
