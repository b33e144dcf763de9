"""The paper's experiments over the batch machinery: the efficiency experiment, the
α table (Table I) and the evaluation of the ego's causality labels."""
