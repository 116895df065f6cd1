"""Errors that reach the user as one line, never as a traceback."""


class UserError(Exception):
    """A problem with the user's input (file, parameter, message).

    The CLI prints ``softbody: error: <message>`` and exits with code 2; the server shows the
    message as a notification and keeps its previous state.
    """
