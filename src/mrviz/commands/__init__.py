"""Sub-commands of the ``mrviz`` CLI, one module each.

Every module here (not starting with ``_``) defines ``register(subparsers)``,
which adds its parser and sets ``func=run`` with ``run(args) -> int``. The CLI
discovers them, so adding a command never edits a shared file.
"""
