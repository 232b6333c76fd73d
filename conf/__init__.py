"""The app configs as a package (``pkg://thor2exp.conf``): setup.py maps this folder to ``thor2exp.conf`` so that
an installed wheel ships them; in a source checkout the apps read this folder directly."""
