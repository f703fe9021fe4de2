"""Keyframe store, write-ahead log, checkpoints and start-up recovery (docs/storage.md).

Import from the modules (``storage.wal``, ``storage.checkpoint``, ``storage.recovery``): this
package is imported by the settings, so it imports nothing heavy itself.
"""
