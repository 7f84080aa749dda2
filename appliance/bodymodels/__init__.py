"""bodymodels."""
