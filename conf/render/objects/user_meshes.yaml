# Your own textured meshes: write a manifest (docs/render.md) and point `manifest` at it (a relative path is
# relative to the folder the command was started from)
# (thor2-render render/objects=user_meshes render.objects.manifest=/path/to/manifest.yaml).
source: manifest
seed: 0
manifest: ???
include: []
