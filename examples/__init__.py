"""Example tasks of one's own, for docs/own-task.md (run with ``--env examples.MODULE:CLASS``)."""
