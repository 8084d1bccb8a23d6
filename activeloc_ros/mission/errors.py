"""The two errors of mission handling: MissionError for users, FieldError inside the schema."""


class MissionError(ValueError):
    """
    Invalid or unreadable mission description.

    The message is ``'<source>: <field>: <reason>'`` (empty parts are left out, e.g.
    ``'<source>: <reason>'`` for file-level problems); the parts are kept as attributes.
    ``MissionError('whole message')`` also works (and makes the error picklable).
    """

    def __init__(self, source: str, field: str = '', reason: str = ''):
        self.source = source
        self.field = field
        self.reason = reason
        parts = [p for p in (source, field, reason) if p]
        super().__init__(': '.join(parts))


class FieldError(ValueError):
    """
    One field failed its check: ``path`` (e.g. ``'targets[1].prior_cov'``) and ``reason``.

    The schema raises it without knowing where the data came from; the loader turns it into
    a MissionError that names the source.
    """

    def __init__(self, path: str, reason: str = ''):
        self.path = path
        self.reason = reason
        super().__init__(': '.join(p for p in (path, reason) if p))
