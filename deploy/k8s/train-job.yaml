# Trains the twelve (category, model) pairs in parallel: pod N trains pair N of `shapepose train
# --job-index` (categories bottle, bowl, can, mug; models vae, gqn, vaesp). `--resume` makes a
# rescheduled or retried pod continue its run from the last checkpoint; a stopped pod (SIGTERM)
# finishes its step and checkpoints first, well within the grace period. `--refit` then fits the
# VAE's and VAEsp's planner transition to the frozen encoder (docs/training.md, "The planner's
# transition"), which a pod rescheduled after it does not redo; one stopped during it refits again
# from the joint weights.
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
      # The trainer needs no Kubernetes API access.
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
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
            - --refit
            - --metrics-addr
            - 0.0.0.0:9100
            - --log-format
            - json
          env:
            - name: JOB_COMPLETION_INDEX
              valueFrom:
                fieldRef:
                  fieldPath: metadata.annotations['batch.kubernetes.io/job-completion-index']
            # The root filesystem is read-only: Mesa's runtime folder and shader cache live on
            # the emptyDir at /tmp.
            - name: XDG_RUNTIME_DIR
              value: /tmp/runtime
            - name: XDG_CACHE_HOME
              value: /tmp/cache
          ports:
            - name: metrics
              containerPort: 9100
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            privileged: false
            capabilities:
              drop: ["ALL"]
          # A VAEsp at batch 32 on the CPU peaks at about 1.1 GiB resident (measured with `ps`
          # on the generalising can run, 2026-12-17); the GQN and the VAE take less.
          resources:
            requests:
              cpu: "2"
              memory: 1536Mi
            limits:
              memory: 3Gi
          volumeMounts:
            - name: runs
              mountPath: /runs
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: runs
          persistentVolumeClaim:
            claimName: shapepose-runs
        - name: tmp
          emptyDir:
            sizeLimit: 256Mi
