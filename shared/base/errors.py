"""The one exception type for user mistakes: commands print its message on one line and exit 2."""


class UserError(Exception):
    """A problem with the user's input (bad argument, missing or corrupt file).

    Its message is a single line that names the problem and, where there is a choice,
    the valid options. Command-line entry points catch it; nothing else should.
    """
