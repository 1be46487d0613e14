//! Sharded trajectory store (filled in by the store work).
