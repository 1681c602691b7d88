//! corra's LLM bridge: asks a language model (or the rules) for the lambda vector of the
//! newest traffic frame, validates the answer and publishes it as advice.
//!
//! Modules: [`secret`] (API keys), [`scene`] (the frame as the algorithm sees it),
//! [`prompt`] (template and answer schema), [`client`] (one bounded HTTP query),
//! [`validate`] (nothing the provider says is trusted), [`local_server`] (the local test
//! LLM's server, for tests and `corra experiment`).

pub mod client;
pub mod daemon;
pub mod decide;
pub mod decision_log;
pub mod local_server;
pub mod prompt;
pub mod scene;
pub mod secret;
pub mod stats;
pub mod validate;
