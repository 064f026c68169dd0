# The HTTP server over the shared runs volume: it serves every checkpoint there and loads new or
# changed ones while it runs (the training pods' checkpoints appear without a restart). Ready once
# models are loaded and the renderer is up; SIGTERM drains requests in flight.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: shapepose-server
spec:
  replicas: 1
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
      # Longer than the server's 60 s request timeout plus the pre-stop pause: a rollout lets
      # every request in flight finish.
      terminationGracePeriodSeconds: 75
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
          ports:
            - name: http
              containerPort: 8080
          lifecycle:
            # Endpoints drop the pod before it stops accepting: no connection is refused.
            preStop:
              exec:
                command: ["sleep", "5"]
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            failureThreshold: 3
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 5
            failureThreshold: 60
          resources:
            requests:
              cpu: "2"
              memory: 4Gi
            limits:
              memory: 8Gi
          volumeMounts:
            - name: runs
              mountPath: /runs
              readOnly: true
      volumes:
        - name: runs
          persistentVolumeClaim:
            claimName: shapepose-runs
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
