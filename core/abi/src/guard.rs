//! The guards every call across the plugin boundary goes through: panics
//! caught and turned into errors naming the plugin (no unwinding across
//! the boundary), array lengths checked, configuration text parsed
//! strictly. A leaf module: the trait files and `export` use it; it uses
//! only `types`.

use std::any::Any;
use std::panic::{catch_unwind, AssertUnwindSafe};

use abi_stable::std_types::{RResult, RString};

use crate::types::{ModelSetupV3, PluginError};

/// Text of a panic payload.
fn panic_text(payload: &(dyn Any + Send)) -> String {
    if let Some(s) = payload.downcast_ref::<&str>() {
        (*s).to_string()
    } else if let Some(s) = payload.downcast_ref::<String>() {
        s.clone()
    } else {
        "(non-string panic payload)".to_string()
    }
}

thread_local! {
    /// Guards active on this thread, and where the last guarded panic was.
    static GUARDED: std::cell::Cell<u32> = const { std::cell::Cell::new(0) };
    static PANIC_AT: std::cell::RefCell<Option<String>> = const { std::cell::RefCell::new(None) };
}

/// A panic inside [`guard`] becomes the error it returns: the plugin's
/// panic hook (a plugin links its own standard library) records where it
/// happened instead of printing to stderr; panics elsewhere print as
/// before.
fn install_quiet_hook() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let previous = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            if GUARDED.with(|g| g.get()) > 0 {
                let at = info
                    .location()
                    .map(|l| format!("{}:{}:{}", l.file(), l.line(), l.column()));
                PANIC_AT.with(|p| *p.borrow_mut() = at);
            } else {
                previous(info);
            }
        }));
    });
}

/// Run `f`, turning a panic into a [`PluginError`] that names `who` and
/// where it panicked, and prefixing `who` to ordinary errors. Every
/// exported function goes through this: a panic must never cross
/// `extern "C"`.
pub fn guard<T>(who: &str, f: impl FnOnce() -> Result<T, PluginError>) -> RResult<T, PluginError> {
    install_quiet_hook();
    GUARDED.with(|g| g.set(g.get() + 1));
    let r = catch_unwind(AssertUnwindSafe(f));
    GUARDED.with(|g| g.set(g.get() - 1));
    match r {
        Ok(Ok(v)) => RResult::ROk(v),
        Ok(Err(e)) => RResult::RErr(e),
        Err(payload) => {
            let at = PANIC_AT.with(|p| p.borrow_mut().take());
            RResult::RErr(PluginError::new(format!(
                "{who} panicked: {}{}",
                panic_text(payload.as_ref()),
                at.map(|a| format!(" (at {a})")).unwrap_or_default()
            )))
        }
    }
}

/// Error unless `got == Some(want)`.
pub(crate) fn check_len(what: &str, got: Option<usize>, want: usize) -> Result<(), PluginError> {
    match got {
        Some(n) if n == want => Ok(()),
        Some(n) => Err(PluginError::new(format!(
            "array `{what}` has {n} entries, expected {want}"
        ))),
        None => Err(PluginError::new(format!(
            "the components of `{what}` have different lengths"
        ))),
    }
}

/// Parse a model's configuration text strictly. On error, find the key the
/// error points at (the text the runtime sends has one `key = value` per
/// line) so that the runtime can report the case file's line.
pub fn parse_config<T: serde::de::DeserializeOwned>(text: &str) -> Result<T, PluginError> {
    toml::from_str(text).map_err(|e| {
        let key = e.span().and_then(|span| {
            let line_start = text[..span.start.min(text.len())].rfind('\n').map_or(0, |p| p + 1);
            let line = text[line_start..].lines().next().unwrap_or("");
            line.split_once('=')
                .map(|(k, _)| k.trim().trim_matches('"').to_string())
                .filter(|k| !k.is_empty())
        });
        PluginError {
            message: RString::from(e.message().trim().to_string()),
            key: key.map(RString::from).into(),
        }
    })
}

impl ModelSetupV3<'_> {
    /// Parse the model's configuration table strictly (use
    /// `#[serde(deny_unknown_fields)]` on `T`). Errors name the offending
    /// key, so the runtime can point at its line in the case file.
    pub fn parse_config<T: serde::de::DeserializeOwned>(&self) -> Result<T, PluginError> {
        parse_config(self.config.as_str())
    }
}
