"""`curvvae-router`: a Zenoh router process for deployments that outgrow one host.

On one machine nothing needs it (services form the embedded loopback mesh); across
machines each host's services connect to their router. Its ACL / TLS setup is a
Zenoh JSON5 file passed as `--zenoh-config-file` (see deploy/).
"""
