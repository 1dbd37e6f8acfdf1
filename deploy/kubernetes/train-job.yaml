# Train one building's policy: /data/building-42.csv -> /models/building-42.onnx (the service names it by its stem).
# Copy it per building (name, --data, --out). The service loads models at start-up: roll it out afterwards,
#   kubectl rollout restart deployment/dpc-service
# (maxUnavailable 0 and the readiness probe keep it serving during the roll).
apiVersion: batch/v1
kind: Job
metadata:
  name: dpc-train-building-42
  labels:
    app.kubernetes.io/name: dpc-trainer
    app.kubernetes.io/part-of: dpc-buildings
    dpc-buildings/building: building-42
spec:
  backoffLimit: 1
  activeDeadlineSeconds: 7200
  ttlSecondsAfterFinished: 86400
  template:
    metadata:
      labels:
        app.kubernetes.io/name: dpc-trainer
        app.kubernetes.io/part-of: dpc-buildings
    spec:
      restartPolicy: Never
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: trainer
          image: dpc-trainer:0.1.0
          imagePullPolicy: IfNotPresent
          args: ["--data", "/data/building-42.csv", "--out", "/models/building-42.onnx", "--work", "/work/ssm"]
          env:
            - name: HOME
              value: /tmp
            - name: OMP_NUM_THREADS
              value: "2"
          resources:
            requests:
              cpu: "2"
              memory: 2Gi
            limits:
              cpu: "2"
              memory: 4Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: data
              mountPath: /data
              readOnly: true
            - name: models
              mountPath: /models
            - name: work
              mountPath: /work
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: data
          persistentVolumeClaim:
            claimName: dpc-data
            readOnly: true
        - name: models
          persistentVolumeClaim:
            claimName: dpc-models
        - name: work
          emptyDir: {}
        - name: tmp
          emptyDir: {}
