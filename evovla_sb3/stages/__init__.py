"""Stage dictionaries: schema and loader, QC filters, discovery backends, recall metric."""

from evovla_sb3.stages.dictionary import (
    StageDictionary,
    StageDictionaryError,
    Triplet,
    from_json,
    load_dictionary,
)

__all__ = ["StageDictionary", "StageDictionaryError", "Triplet", "from_json", "load_dictionary"]
