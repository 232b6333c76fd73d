# Manifest of user meshes (thor2exp.render.load_mesh_manifest). `root` is relative to this file's folder;
# each `path` is relative to `root`. hpr = Panda3D setHpr angles in degrees (H about Z, P about X, R about Y).
root: ../../../../shared/assets/meshes
objects:
  - {name: soap, path: soap/textured.obj, hpr: [0, 0, 0], scale: 1.0, category: kitchen}
  - {name: stapler_1, path: stapler_1/textured.obj, hpr: [0, 0, 0], scale: 1.0, category: tools}
  - {name: toothpaste_1, path: toothpaste_1/textured.obj, hpr: [0, 0, 0], scale: 1.0, category: kitchen}
