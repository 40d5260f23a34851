"""Research code: the methods of Table I and their settings, training, evaluation, analysis, figures
and datasets. Install with the `research` extra."""
