# Where the apps write (the one place for THOR2EXP_OUTPUTS; like lightning-hydra-template's paths group).
# Every relative path is relative to the folder the command was started from (docs/ARCHITECTURE.md, "Paths").
#   thor2-prepare paths.output_root=/scratch/me/thor2     # or: export THOR2EXP_OUTPUTS=/scratch/me/thor2
output_root: ${oc.env:THOR2EXP_OUTPUTS,outputs}   # run folders: <output_root>/<app>/<time>/, sweeps: <app>_multirun/
cache_dir: ${paths.output_root}/cache             # descriptor cache; the colour network lives in <cache_dir>/colornet
data_dir: ${paths.output_root}/data               # rendered data (thor2-render: <data_dir>/views, <data_dir>/scenes)
