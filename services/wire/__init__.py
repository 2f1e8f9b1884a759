"""What crosses a process boundary: protos, the chunk codec, input limits, roles and secrets,
token auth and TLS, gRPC helpers, the learner group's signed messages, deployment settings,
Prometheus metrics. The base of the service packages: imports only the library."""
