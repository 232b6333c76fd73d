# Your own textured meshes: write a manifest (docs/render.md) and point `manifest` at it
# (thor2-render render/objects=user_meshes render.objects.manifest=/path/to/manifest.yaml).
source: manifest
seed: 0
manifest: ???
include: []
