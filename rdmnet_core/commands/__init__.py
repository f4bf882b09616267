"""Sub-commands of the ``rdmnet`` CLI; each module exposes ``add_arguments(parser)`` and ``main(args)``."""
