# @package hydra.launcher
# Hydra's default: the jobs of a sweep one after another in this process (hydra/launcher=basic).
_target_: hydra._internal.core_plugins.basic_launcher.BasicLauncher
