//! The one place where the Python boundary is crossed.
//!
//! The interpreter is embedded (pyo3, no auto-initialize) and bound to the project's venv: it is
//! initialised with a `PyConfig` whose `executable` is the venv's `bin/python`, so CPython reads
//! `pyvenv.cfg` and finds the venv's site-packages whatever PATH says. Python exceptions become
//! `anyhow` errors carrying the traceback text, here and nowhere else.

use std::{
    collections::BTreeMap,
    ffi::{CStr, CString},
    path::PathBuf,
    sync::OnceLock,
};

use anyhow::{anyhow, bail, Result};
use pyo3::{ffi, prelude::*, types::PyModule};

pub mod engine;

/// The set-up command named whenever the venv is missing or broken.
pub const SETUP_HINT: &str = "run `make setup` (scripts/setup/setup.sh) in the cos-grf checkout";

/// The bridge module, embedded so that the binary runs from anywhere.
const BRIDGE_SOURCE: &CStr =
    match CStr::from_bytes_with_nul(concat!(include_str!("../../python_bridge/cos_grf_bridge.py"), "\0").as_bytes()) {
        Ok(source) => source,
        Err(_) => panic!("python_bridge/cos_grf_bridge.py must not contain NUL bytes"),
    };

/// The venv interpreter the binary was built against; `COS_GRF_PYTHON` overrides it.
pub fn venv_python() -> PathBuf {
    std::env::var_os("COS_GRF_PYTHON").map(PathBuf::from).unwrap_or_else(|| PathBuf::from(env!("COS_GRF_BUILD_PYTHON")))
}

/// Initialises the embedded interpreter once, bound to [`venv_python`].
pub fn initialize() -> Result<()> {
    static STATE: OnceLock<Result<(), String>> = OnceLock::new();
    STATE.get_or_init(|| init_bound_to_venv().map_err(|e| format!("{e:#}"))).clone().map_err(|e| anyhow!(e))
}

fn init_bound_to_venv() -> Result<()> {
    let python = venv_python();
    if !python.exists() {
        bail!("the project's Python venv is missing ({} does not exist): {SETUP_HINT}", python.display());
    }
    let executable = CString::new(python.to_string_lossy().as_bytes())?;
    // SAFETY: the PyConfig API used as CPython documents it; runs once (OnceLock), before any
    // other pyo3 call, and releases the GIL at the end so that `Python::attach` can take it.
    unsafe {
        if ffi::Py_IsInitialized() != 0 {
            bail!("the Python interpreter was initialised before cos-grf could bind it to the venv");
        }
        let mut config = std::mem::MaybeUninit::<ffi::PyConfig>::zeroed();
        ffi::PyConfig_InitPythonConfig(config.as_mut_ptr());
        let mut config = config.assume_init();
        // Rust owns the process: no Python signal handlers (Ctrl-C stays Rust's), our argv is not
        // Python's, and PYTHONHOME/PYTHONPATH of the caller cannot point it elsewhere.
        config.install_signal_handlers = 0;
        config.parse_argv = 0;
        config.use_environment = 0;
        // pyo3 never finalises the interpreter: unbuffered, nothing printed is lost.
        config.buffered_stdio = 0;
        let status = ffi::PyConfig_SetBytesString(&mut config, &mut config.executable, executable.as_ptr());
        if ffi::PyStatus_Exception(status) != 0 {
            ffi::PyConfig_Clear(&mut config);
            bail!("cannot configure Python: {}", status_message(status));
        }
        let status = ffi::Py_InitializeFromConfig(&config);
        ffi::PyConfig_Clear(&mut config);
        if ffi::PyStatus_Exception(status) != 0 {
            bail!("cannot start Python from {}: {} ({SETUP_HINT})", python.display(), status_message(status));
        }
        ffi::PyEval_SaveThread();
    }
    Ok(())
}

unsafe fn status_message(status: ffi::PyStatus) -> String {
    if status.err_msg.is_null() {
        "unknown error".into()
    } else {
        CStr::from_ptr(status.err_msg).to_string_lossy().into_owned()
    }
}

/// A Python exception as an error: its type, message and traceback.
pub fn to_error(py: Python<'_>, err: PyErr) -> anyhow::Error {
    let traceback = err.traceback(py).and_then(|tb| tb.format().ok()).unwrap_or_default();
    anyhow!("Python error: {err}\n{traceback}")
}

/// Runs `f` with the interpreter attached and the bridge module imported.
pub fn with_bridge<R>(f: impl for<'py> FnOnce(Python<'py>, &Bound<'py, PyModule>) -> PyResult<R>) -> Result<R> {
    initialize()?;
    Python::attach(|py| {
        let bridge = bridge_module(py).map_err(|e| to_error(py, e))?;
        f(py, &bridge).map_err(|e| to_error(py, e))
    })
}

fn bridge_module<'py>(py: Python<'py>) -> PyResult<Bound<'py, PyModule>> {
    // Executed once and kept here, not looked up in sys.modules: a module being executed is
    // already listed there, and another thread could pick it up half-initialised while the
    // first one's imports had released the GIL.
    static BRIDGE: pyo3::sync::PyOnceLock<Py<PyModule>> = pyo3::sync::PyOnceLock::new();
    let module = BRIDGE.get_or_try_init(py, || {
        PyModule::from_code(py, BRIDGE_SOURCE, c"python_bridge/cos_grf_bridge.py", c"cos_grf_bridge").map(Bound::unbind)
    })?;
    Ok(module.bind(py).clone())
}

/// Facts about the embedded interpreter and the gfootball engine (`cos-grf doctor`).
pub fn describe() -> Result<BTreeMap<String, String>> {
    with_bridge(|_py, bridge| bridge.call_method0("describe")?.extract())
}
