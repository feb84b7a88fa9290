"""The exception for user mistakes: the CLI prints its message on one line and exits 2."""


class DemoscrubError(ValueError):
    """A problem with what the user gave (a file, a column, an option), said so it can be fixed."""


def check_choice(kind: str, value, choices) -> None:
    """Refuse ``value`` unless it is one of ``choices``, naming them."""
    if value not in choices:
        raise DemoscrubError(
            f"unknown {kind} {value!r}; expected one of {', '.join(str(c) for c in choices)}"
        )
