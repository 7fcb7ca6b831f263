"""The ``robot`` subcommands beyond ``sim``, ``eval`` and ``bench``, one module each.

Each module defines ``register(sub)``, which adds its parser to the ``robot`` command's
subparsers (``sub.add_parser(NAME, ...)``) and sets ``func=run`` as its default, and
``run(args) -> int``. Modules import their heavy dependencies inside ``run`` so that
``robot --help`` and the client commands start fast.
"""

#: module names under ``robot.commands``, in the order ``robot --help`` lists them
MODULES: tuple[str, ...] = (
    "run", "drive", "teleop", "check", "motors_off", "calibrate", "replay", "report", "world", "dataset", "train",
)
