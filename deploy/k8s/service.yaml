# Headless: DNS returns one A record per ready pod, so gRPC clients (the "round_robin" load
# balancing policy on dns:///hydra-server.<namespace>.svc:50051) spread calls over replicas. A
# ClusterIP Service would pin each long-lived HTTP/2 connection, and with it every call, to one
# pod. Drive streams stay on the replica they started on either way.
apiVersion: v1
kind: Service
metadata:
  name: hydra-server
  labels:
    app.kubernetes.io/name: hydra-server
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: hydra-server
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: grpc
    - name: metrics
      port: 9100
      targetPort: metrics
      protocol: TCP
      appProtocol: http
