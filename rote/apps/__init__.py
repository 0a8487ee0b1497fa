"""The top layer: the ``rote`` command line (:mod:`rote.apps.cli`, one module
per sub-command in :mod:`rote.apps.commands`), the demo (:mod:`rote.apps.demo`)
and its report (:mod:`rote.apps.report`, :mod:`rote.apps.plots`), and the
size diagnostic (:mod:`rote.apps.diagnose`)."""
