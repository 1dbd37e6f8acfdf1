# One stable address for every replica: http://dpc-service/v1/control inside the cluster.
apiVersion: v1
kind: Service
metadata:
  name: dpc-service
  labels:
    app.kubernetes.io/name: dpc-service
    app.kubernetes.io/part-of: dpc-buildings
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: dpc-service
  ports:
    - name: http
      port: 80
      targetPort: http
      protocol: TCP
