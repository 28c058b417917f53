# Training examples at scale: an Indexed Job in which completion index i
# rasterizes every N-th WOMD file (files i, i+N, i+2N, … of the sorted list)
# into its own shard folder /shards/part-i. The shard folders are then the
# `shards` list of train-air / train-air2 and anchors (`--shards
# /shards/part-0 /shards/part-1 …`). See deploy/TRAINING.md.
#
# Image: the Dockerfile's trainer target,
#   docker build --target trainer -t registry.example.com/air2-train:0.1.0 .
# (air2-train built with `cargo build --release --locked -p air2-train`).
#
# Volumes: `womd` holds the *.tfrecord* files (read-only, ReadOnlyMany), and
# `shards` receives the output (ReadWriteMany: all pods write at once, each
# to its own folder). Object store instead of a shared volume: sync the
# index's files down to an emptyDir before the run and the shard up after it
# (an init container and a second container with the store's CLI, e.g.
# `gcloud storage cp` / `aws s3 cp`), or mount the bucket with a CSI driver
# (gcsfuse, s3 mountpoint); the command below is unchanged.
#
# Interaction examples: set KIND=interaction-green, or
# KIND=interaction-rerasterized with AIR=/models/air.onnx (mount it).
#
# A re-run of a finished index would write into an existing folder: the
# wrapper skips an index whose shard is complete (meta.json present) and
# starts an incomplete one afresh, so retries (backoffLimitPerIndex) are safe.
apiVersion: batch/v1
kind: Job
metadata:
  name: air2-examples
  labels:
    app.kubernetes.io/name: air2-train
    app.kubernetes.io/component: examples
spec:
  completionMode: Indexed
  # N: the number of output shards; SHARDS below must equal it (checked by
  # scripts/check-deploy.sh).
  completions: 16
  # P: pods at once (each uses the cores of its CPU limit: files in parallel).
  parallelism: 4
  backoffLimitPerIndex: 2
  maxFailedIndexes: 0
  ttlSecondsAfterFinished: 86400
  template:
    metadata:
      labels:
        app.kubernetes.io/name: air2-train
        app.kubernetes.io/component: examples
    spec:
      restartPolicy: Never
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: examples
          image: registry.example.com/air2-train:0.1.0
          imagePullPolicy: IfNotPresent
          env:
            - name: SHARDS
              value: "16"
            - name: KIND
              value: marginal
            - name: AIR
              value: ""
          # $JOB_COMPLETION_INDEX is set by Kubernetes for Indexed Jobs.
          command:
            - /bin/sh
            - -ec
            - |
              i=$JOB_COMPLETION_INDEX
              out=/shards/part-$i
              if [ -f "$out/meta.json" ]; then
                echo "index $i: $out is complete, nothing to do"; exit 0
              fi
              rm -rf "$out"
              set --
              n=0
              for f in /data/womd/*.tfrecord*; do
                [ -f "$f" ] || continue
                if [ $((n % SHARDS)) -eq "$i" ]; then set -- "$@" "$f"; fi
                n=$((n + 1))
              done
              if [ "$#" -eq 0 ]; then
                echo "index $i: no files (of $n) for this index"; exit 0
              fi
              echo "index $i: $# of $n files -> $out"
              if [ -n "$AIR" ]; then
                exec air2-train examples --kind "$KIND" --air "$AIR" --out "$out" --scenarios "$@"
              fi
              exec air2-train examples --kind "$KIND" --out "$out" --scenarios "$@"
          resources:
            requests:
              cpu: "4"
              memory: 4Gi
            limits:
              cpu: "4"
              memory: 4Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: womd
              mountPath: /data/womd
              readOnly: true
            - name: shards
              mountPath: /shards
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: womd
          persistentVolumeClaim:
            claimName: womd
            readOnly: true
        - name: shards
          persistentVolumeClaim:
            claimName: air2-shards
        - name: tmp
          emptyDir: {}
