"""Paper Table I: the trial (:mod:`.trial`), the table and its batch (:mod:`.table`), the
figures (:mod:`.figures`)."""
