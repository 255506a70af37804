"""The one error family shown to users as a sentence (no traceback, exit code 2)."""


class UserError(Exception):
    """Something the user can fix: the message is one sentence naming what and where."""
