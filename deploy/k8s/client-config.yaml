# How a client inside the cluster reaches the servers, as tests/test_fleet.py runs it on loopback:
# the target resolves the headless Service (service.yaml) to one address per ready pod, and the
# gRPC service config spreads calls over them round-robin, watches each pod's grpc.health.v1
# status (NOT_SERVING while warming up or draining: no new calls) and retries the idempotent unary
# calls on UNAVAILABLE. hydra_client applies this service config by default; a client in another
# language passes HYDRA_SERVICE_CONFIG as its default service config. In another namespace,
# replace "default" in HYDRA_TARGET. tests/test_deploy.py checks both values against hydra_client
# and service.yaml. Use with envFrom (configMapRef: hydra-client), e.g.
# `hydra-sim eval --server "$HYDRA_TARGET" ...`.
apiVersion: v1
kind: ConfigMap
metadata:
  name: hydra-client
  labels:
    app.kubernetes.io/name: hydra-server
    app.kubernetes.io/component: client-config
data:
  HYDRA_TARGET: dns:///hydra-server.default.svc.cluster.local:50051
  HYDRA_SERVICE_CONFIG: |
    {
      "loadBalancingConfig": [{"round_robin": {}}],
      "healthCheckConfig": {"serviceName": "hydra.v1.HydraPlanner"},
      "methodConfig": [{
        "name": [{"service": "hydra.v1.HydraPlanner", "method": "Plan"},
                 {"service": "hydra.v1.HydraPlanner", "method": "FollowPath"},
                 {"service": "hydra.v1.HydraPlanner", "method": "GetModelInfo"}],
        "retryPolicy": {"maxAttempts": 3, "initialBackoff": "0.050000000s", "maxBackoff": "0.500000000s",
                        "backoffMultiplier": 2, "retryableStatusCodes": ["UNAVAILABLE"]}
      }]
    }
