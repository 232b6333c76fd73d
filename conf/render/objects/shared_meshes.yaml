# The real scanned meshes beside the checkout (../shared/assets/meshes; absent on a user's machine).
# `manifest` is resolved against the repository root by the render app.
source: manifest
seed: 0
manifest: conf/render/manifests/shared_meshes.yaml
include: []
