"""Exceptions raised by the data readers and the batched loader.

Every message names the file (and, for list files, the 1-based line number) that is at fault, so
that a bad dataset fails with a sentence, not with a traceback from deep inside OpenCV or numpy.
"""


class DataError(ValueError):
    """A dataset file is missing, unreadable, corrupt or inconsistent."""


class SplitFileError(DataError):
    """A split list (train/test file list) has a malformed line."""


class MissingFileError(DataError):
    """A file that the dataset layout requires does not exist."""


class CorruptFileError(DataError):
    """A file exists but cannot be decoded or has the wrong content (shape, field count, ...)."""


class LoaderError(DataError):
    """An item failed to load inside the batched loader; the message names the item and file."""
