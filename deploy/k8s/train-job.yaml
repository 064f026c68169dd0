# Trains the twelve (category, model) pairs in parallel: pod N trains pair N of `shapepose train
# --job-index` (categories bottle, bowl, can, mug; models vae, gqn, vaesp). `--resume` makes a
# rescheduled or retried pod continue its run from the last checkpoint; a stopped pod (SIGTERM)
# finishes its step and checkpoints first, well within the grace period.
apiVersion: batch/v1
kind: Job
metadata:
  name: shapepose-train
spec:
  completionMode: Indexed
  completions: 12
  parallelism: 12
  backoffLimitPerIndex: 3
  maxFailedIndexes: 12
  template:
    metadata:
      labels:
        app.kubernetes.io/name: shapepose-train
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9100"
        prometheus.io/path: /metrics
    spec:
      restartPolicy: Never
      terminationGracePeriodSeconds: 120
      containers:
        - name: train
          image: shapepose
          # A locally built or preloaded image; set a registry and tag in kustomization.yaml.
          imagePullPolicy: IfNotPresent
          args:
            - train
            - --job-index
            - $(JOB_COMPLETION_INDEX)
            - --config-dir
            - /app/config
            - --runs
            - /runs
            - --resume
            - --metrics-addr
            - 0.0.0.0:9100
            - --log-format
            - json
          env:
            - name: JOB_COMPLETION_INDEX
              valueFrom:
                fieldRef:
                  fieldPath: metadata.annotations['batch.kubernetes.io/job-completion-index']
          ports:
            - name: metrics
              containerPort: 9100
          resources:
            requests:
              cpu: "2"
              memory: 4Gi
            limits:
              memory: 8Gi
          volumeMounts:
            - name: runs
              mountPath: /runs
      volumes:
        - name: runs
          persistentVolumeClaim:
            claimName: shapepose-runs
