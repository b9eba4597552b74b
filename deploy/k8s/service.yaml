# Headless: DNS returns one A record per ready pod, so gRPC clients (hydra_client's default
# round_robin over dns:///hydra-server.<namespace>.svc.cluster.local:50051, client-config.yaml)
# spread calls over replicas. A ClusterIP Service would pin each long-lived HTTP/2 connection, and
# with it every call, to one pod. Drive streams stay on the replica they started on either way.
# gRPC resolves the name again only when a connection fails (then at most every 30 s): a client
# that connected before the autoscaler added a pod sends that pod nothing until then.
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
