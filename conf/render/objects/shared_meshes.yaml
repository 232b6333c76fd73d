# The real scanned meshes beside the checkout (../shared/assets/meshes; absent on a user's machine).
# `pkg://thor2exp.conf/<file>` names a file shipped with these configs (the one exception to the rule that a
# relative path is relative to the folder the command was started from).
source: manifest
seed: 0
manifest: pkg://thor2exp.conf/render/manifests/shared_meshes.yaml
include: []
