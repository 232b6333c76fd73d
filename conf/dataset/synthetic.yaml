# The synthetic view library written by thor2-render job=views (docs/FORMATS.md).
# Keys = thor2exp.data.synthetic.SyntheticLibrary arguments.
_target_: thor2exp.data.synthetic.SyntheticLibrary
root: ???                  # the folder holding library.json
require_complete: true     # every object needs its COMPLETE marker (a finished render)
check_files: false         # also stat every view file on construction
