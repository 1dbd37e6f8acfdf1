# The DPC service: stateless, so it scales by replicas (the HorizontalPodAutoscaler in hpa.yaml sets them).
# One uvicorn worker per pod: the cluster, not the pod, spreads the load, and CPU requests stay honest.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: dpc-service
  labels:
    app.kubernetes.io/name: dpc-service
    app.kubernetes.io/part-of: dpc-buildings
spec:
  replicas: 2
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: dpc-service
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: dpc-service
        app.kubernetes.io/part-of: dpc-buildings
    spec:
      terminationGracePeriodSeconds: 30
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
              app.kubernetes.io/name: dpc-service
      containers:
        - name: service
          image: dpc-service:0.1.0
          imagePullPolicy: IfNotPresent
          ports:
            - name: http
              containerPort: 8000
              protocol: TCP
          env:
            - name: DPC_MODEL_DIR
              value: /models
            - name: DPC_WORKERS
              value: "1"
            - name: DPC_API_KEYS
              valueFrom:
                secretKeyRef:
                  name: dpc-api-keys
                  key: keys.json
                  optional: true
          resources:
            requests:
              cpu: 500m
              memory: 192Mi
            limits:
              cpu: "1"
              memory: 384Mi
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 2
            failureThreshold: 30
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
          lifecycle:
            preStop:
              # Keep serving while the endpoint is removed from the Service, then SIGTERM drains in-flight requests.
              exec:
                command: ["sleep", "5"]
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: models
              mountPath: /models
              readOnly: true
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: models
          persistentVolumeClaim:
            claimName: dpc-models
            readOnly: true
        - name: tmp
          emptyDir:
            sizeLimit: 64Mi
