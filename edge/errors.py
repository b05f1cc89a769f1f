"""The one family of errors the tools report to people.

Every error meant for a person (a missing file, a corrupt recording, a model that does not
match the camera, a busy port) derives from `EdgeError`; its message says what is wrong and
what to do, on one line. The command-line tools print it and exit; tracebacks are for bugs.
"""


class EdgeError(Exception):
    """An error for people: the message names the thing, the problem and the remedy."""
