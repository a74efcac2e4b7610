"""The results contract (schema), the study Dataset, its files and the statistics over episodes."""
