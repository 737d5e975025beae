"""Reading a run's ``metrics.csv`` in tests."""
import csv


def read_csv(path) -> tuple[list[str], list[list[str]]]:
    """``(header, rows)`` of a CSV file, every cell as written."""
    with open(path) as handle:
        rows = list(csv.reader(handle))
    return rows[0], rows[1:]
