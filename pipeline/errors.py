"""The one exception type the CLI turns into a clean message and exit 2."""


class UserError(Exception):
    """Bad input from the user (file, option, data): message says what and what to do."""
