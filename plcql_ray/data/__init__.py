"""The joint-transition dataset format, its writer, validator and readers."""

from plcql_ray.data.reader import iter_batches, load_arrays, load_card, read_dataset
from plcql_ray.data.schema import DatasetCard, DatasetError, columns_for
from plcql_ray.data.validate import validate_dataset
from plcql_ray.data.writer import DatasetWriter

__all__ = [
    "DatasetCard",
    "DatasetError",
    "DatasetWriter",
    "columns_for",
    "iter_batches",
    "load_arrays",
    "load_card",
    "read_dataset",
    "validate_dataset",
]
