"""The teacher's review: the items a detector scored, ranked most negative first, with a picture
of each, and a page in the browser that takes keep / remove verdicts.

:mod:`~demoscrub.review.items` (ranking) and :mod:`~demoscrub.review.pictures` (drawing) are the
functional core; :mod:`~demoscrub.review.app` is the thin web shell (Starlette, jinja2), imported
only when a page is served (extra ``demoscrub[review]``). The verdicts file is
:mod:`demoscrub.data.decisions`, which ``clean --decisions`` reads.
"""

from demoscrub.review.items import ReviewItem, ReviewSet, rank_items

__all__ = ["ReviewItem", "ReviewSet", "rank_items"]
