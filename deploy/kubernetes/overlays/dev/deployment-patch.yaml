# One core and less memory; AIR2__MODELS__INTRA_THREADS and
# AIR2__SERVER__RASTER_WORKERS follow the CPU limit by themselves (base).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: air2
spec:
  template:
    spec:
      containers:
        - name: air2
          resources:
            requests:
              cpu: "1"
              memory: 512Mi
            limits:
              cpu: "1"
              memory: 512Mi
          env:
            # Readable `kubectl logs` while developing.
            - name: AIR2__LOGGING__FORMAT
              value: human
