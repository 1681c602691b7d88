//! The path lengths iceoryx2 0.10 accepts under `ipc.root_path`, without iceoryx2 itself:
//! the configuration checks `ipc.root_path` and `ipc.prefix` against them, and
//! [`crate::ipc`] (the `ipc` feature) re-exports them.

/// Longest path iceoryx2 0.10 accepts (`iceoryx2_pal_configuration::PATH_LENGTH`).
pub const MAX_PATH_LEN: usize = 255;
/// Most decimal digits of an iceoryx2 port id (a `u128`).
pub const MAX_ID_DIGITS: usize = 39;
/// The longest path iceoryx2 0.10 builds under the root path is a publisher-subscriber
/// connection: `<root_path><prefix><40-hex service hash>_<publisher id>_<subscriber id>.connection`.
/// Its fixed part (hash, two `_`, suffix), bytes.
pub const CONNECTION_NAME_FIXED_LEN: usize = 40 + 2 + ".connection".len();
/// Longest `ipc.root_path` (with its trailing `/`) and `ipc.prefix` together with which
/// every connection path fits, whatever the port ids: 255 - 53 - 2 * 39 = 124. A fresh
/// process's port ids have about 26-33 digits (measured: 140 bytes together worked with
/// two 31-digit ids, 141 failed, `the_root_and_prefix_limit_is_the_one_iceoryx2_applies`);
/// iceoryx2 panics on a longer path when the connection is made, not when the node starts.
pub const MAX_ROOT_AND_PREFIX_LEN: usize =
    MAX_PATH_LEN - CONNECTION_NAME_FIXED_LEN - 2 * MAX_ID_DIGITS;

/// The root path's length as iceoryx2 uses it (a missing trailing `/` is added).
pub fn root_path_len(root_path: &str) -> usize {
    root_path.len() + usize::from(!root_path.ends_with('/'))
}
