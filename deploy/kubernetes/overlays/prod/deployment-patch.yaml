apiVersion: apps/v1
kind: Deployment
metadata:
  name: air2
spec:
  template:
    spec:
      containers:
        - name: air2
          # Placeholder sizing until measured (docs/operations.md#metrics-and-sizing);
          # INTRA_THREADS and RASTER_WORKERS follow the CPU limit (base).
          resources:
            requests:
              cpu: "4"
              memory: 2Gi
            limits:
              cpu: "4"
              memory: 2Gi
          env:
            # Models from the volume instead of the built-in ones, by release
            # folder: changing the folder here changes the pod template, so
            # `kubectl apply -k` rolls the pods and `kubectl rollout undo`
            # goes back to the previous folder. The server
            # checks each file's contract at start-up and refuses one it
            # cannot honour: the pod then never becomes ready and the rollout
            # stalls with the old pods serving.
            - name: AIR2__MODELS__AIR
              value: /models/v1/air.onnx
            # Comma-separated for an ensemble: /models/v1/a.onnx,/models/v1/b.onnx
            - name: AIR2__MODELS__AIR2
              value: /models/v1/air2.onnx
          volumeMounts:
            - name: models
              mountPath: /models
              readOnly: true
      volumes:
        # A ReadOnlyMany claim filled out of band (models-pvc.yaml). On
        # Kubernetes 1.33+ with image volumes enabled, an OCI image that holds
        # only the model files works too and is versioned like the server:
        #   - name: models
        #     image:
        #       reference: registry.example.com/air2-models:2026-09-01
        #       pullPolicy: IfNotPresent
        - name: models
          persistentVolumeClaim:
            claimName: air2-models
            readOnly: true
