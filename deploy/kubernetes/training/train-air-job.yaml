# Training AIR on one GPU: a plain Job (one pod, `nvidia.com/gpu: 1`) that
# runs `air2-train train-air --config /config/air.toml --resume` with burn's
# Vulkan backend (device = "vulkan:0"). See deploy/TRAINING.md, Step 1.
#
# Image: the Dockerfile's trainer-gpu target (air2-train built with
# `--features vulkan`, plus the Vulkan loader libvulkan1),
#   docker build --target trainer-gpu -t registry.example.com/air2-train-gpu:0.1.0 .
# The NVIDIA driver and its Vulkan ICD come from the node: the NVIDIA
# container runtime mounts them when NVIDIA_DRIVER_CAPABILITIES includes
# `graphics` (set in the image and below; compute,utility alone brings no
# Vulkan ICD), and the device plugin sets NVIDIA_VISIBLE_DEVICES.
#
# Order: apply this after examples-job.yaml has completed (every /shards/part-i
# written) and after `air2-train anchors` has written /shards/anchors.json,
# e.g. from a one-off pod of the trainer image that mounts `air2-shards`
# read-write:
#   air2-train anchors --out /shards/anchors.json --shards /shards/part-0 … /shards/part-15
# Then:
#   kubectl apply -f deploy/kubernetes/training/train-air-job.yaml
#   kubectl logs -f job/air2-train-air        # start, "resumed", "trained", export check
#   kubectl exec job/air2-train-air -- tail -f /run/air/log.jsonl   # one line per step
# The run folder is the PVC `air2-train-air-run` (/run/air: config, log.jsonl,
# checkpoint/, and air.onnx at the end). A checkpoint is written every
# `checkpoint_every` steps, and the command always passes --resume (a no-op
# while there is no checkpoint), so a retried pod (backoffLimit), a preempted
# or evicted one (podFailurePolicy: not counted as a failure), and
# `kubectl delete job air2-train-air` followed by applying this file again all
# continue from RUN/checkpoint on the PVC, losing at most checkpoint_every
# steps. Deleting the PVC starts the run afresh. air.toml is read when the pod
# starts: after changing it here, delete and re-apply the Job (a change of
# backbone or anchors needs a fresh run folder).
#
# `shards` must list every part the examples Job writes: /shards/part-0 …
# /shards/part-(completions-1) (checked by scripts/check-deploy.sh).
apiVersion: v1
kind: ConfigMap
metadata:
  name: air2-train-air-config
  labels:
    app.kubernetes.io/name: air2-train
    app.kubernetes.io/component: train-air
data:
  air.toml: |
    # train-air's config (docs/training.md); saved into the run folder.
    device = "vulkan:0"
    shards = [
      "/shards/part-0", "/shards/part-1", "/shards/part-2", "/shards/part-3",
      "/shards/part-4", "/shards/part-5", "/shards/part-6", "/shards/part-7",
      "/shards/part-8", "/shards/part-9", "/shards/part-10", "/shards/part-11",
      "/shards/part-12", "/shards/part-13", "/shards/part-14", "/shards/part-15",
    ]
    anchors = "/shards/anchors.json"
    out = "/run/air"
    name = "air2-air"
    version = "1"
    backbone = "efficient"
    steps = 100000
    batch_size = 32
    learning_rate = 1e-3
    warmup_steps = 1000
    # At most this many steps are lost to a preemption.
    checkpoint_every = 200
    prefetch = 4
    seed = 0
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: air2-train-air-run
  labels:
    app.kubernetes.io/name: air2-train
    app.kubernetes.io/component: train-air
spec:
  accessModes:
    - ReadWriteOnce
  resources:
    requests:
      storage: 10Gi
---
apiVersion: batch/v1
kind: Job
metadata:
  name: air2-train-air
  labels:
    app.kubernetes.io/name: air2-train
    app.kubernetes.io/component: train-air
spec:
  completions: 1
  parallelism: 1
  # Failures of the trainer itself (exit status != 0): retried this often,
  # each retry resuming from the last checkpoint.
  backoffLimit: 4
  # Preemption, eviction and node drains are not the trainer's fault: the
  # replacement pod resumes and the failure does not count.
  podFailurePolicy:
    rules:
      - action: Ignore
        onPodConditions:
          - type: DisruptionTarget
            status: "True"
  ttlSecondsAfterFinished: 86400
  template:
    metadata:
      labels:
        app.kubernetes.io/name: air2-train
        app.kubernetes.io/component: train-air
    spec:
      # Never (not OnFailure): podFailurePolicy requires it, and each retry is
      # a new pod whose predecessor's logs stay readable.
      restartPolicy: Never
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      tolerations:
        - key: nvidia.com/gpu
          operator: Exists
          effect: NoSchedule
      containers:
        - name: train-air
          image: registry.example.com/air2-train-gpu:0.1.0
          imagePullPolicy: IfNotPresent
          command: ["air2-train", "train-air", "--config", "/config/air.toml", "--resume"]
          env:
            - name: NVIDIA_DRIVER_CAPABILITIES
              value: compute,utility,graphics
            # cubecl's kernel and autotune cache (the user cache directory;
            # HOME is /nonexistent and the root file system is read-only).
            - name: XDG_CACHE_HOME
              value: /tmp/cache
          resources:
            requests:
              cpu: "8"
              memory: 32Gi
            limits:
              cpu: "8"
              memory: 32Gi
              nvidia.com/gpu: 1
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: shards
              mountPath: /shards
              readOnly: true
            - name: run
              mountPath: /run
            - name: config
              mountPath: /config
              readOnly: true
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: shards
          persistentVolumeClaim:
            claimName: air2-shards
            readOnly: true
        - name: run
          persistentVolumeClaim:
            claimName: air2-train-air-run
        - name: config
          configMap:
            name: air2-train-air-config
        - name: tmp
          emptyDir: {}
