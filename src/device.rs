//! Where the learner runs: `--device auto|cpu|cuda[:N]` (the `device` training option).
//!
//! libtorch keeps its CUDA backend in `libtorch_cuda.so`. Nothing in this binary refers to that
//! library by symbol, so the linker leaves it out, and in the lean CPU install
//! (`scripts/setup/setup.sh`) it could not load anyway: cuBLAS, cuDNN and the rest are not there. So
//! the binary links the CPU library alone and loads the CUDA one here, at run time, the first
//! time a device other than `cpu` is asked for. libtorch decides once per process whether it
//! has a CUDA backend, the first time anything asks (seeding does), so a command resolves its
//! device before it seeds or builds a network.

use std::fmt;
use std::str::FromStr;
use std::sync::OnceLock;

use anyhow::{bail, Result};
use serde::{Deserialize, Serialize};
use tch::Device;

/// What the command line or a configuration asks for.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub enum DeviceChoice {
    /// The first CUDA device when libtorch sees one, else the CPU.
    #[default]
    Auto,
    Cpu,
    /// A CUDA device (`cuda` is `cuda:0`).
    Cuda(usize),
}

impl DeviceChoice {
    /// The libtorch device, or why it cannot be had (with the fix).
    pub fn resolve(self) -> Result<Device> {
        match self {
            DeviceChoice::Cpu => Ok(Device::Cpu),
            DeviceChoice::Auto => Ok(match cuda() {
                Cuda::Ready { .. } => Device::Cuda(0),
                Cuda::Unavailable(_) => Device::Cpu,
            }),
            DeviceChoice::Cuda(index) => match cuda() {
                Cuda::Ready { devices } if index < *devices => Ok(Device::Cuda(index)),
                Cuda::Ready { devices } => {
                    bail!("--device {self}: libtorch sees {devices} CUDA device(s), numbered from 0")
                }
                Cuda::Unavailable(why) => bail!("--device {self}: {why}; or train on the CPU with --device cpu"),
            },
        }
    }
}

impl fmt::Display for DeviceChoice {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DeviceChoice::Auto => write!(f, "auto"),
            DeviceChoice::Cpu => write!(f, "cpu"),
            DeviceChoice::Cuda(index) => write!(f, "cuda:{index}"),
        }
    }
}

impl FromStr for DeviceChoice {
    type Err = anyhow::Error;

    fn from_str(s: &str) -> Result<Self> {
        let s = s.trim().to_ascii_lowercase();
        match s.as_str() {
            "auto" => Ok(DeviceChoice::Auto),
            "cpu" => Ok(DeviceChoice::Cpu),
            "cuda" | "gpu" => Ok(DeviceChoice::Cuda(0)),
            _ => match s.strip_prefix("cuda:").map(str::parse::<usize>) {
                Some(Ok(index)) => Ok(DeviceChoice::Cuda(index)),
                _ => bail!("device {s:?}: expected auto, cpu, cuda or cuda:N (N the device's number, from 0)"),
            },
        }
    }
}

impl TryFrom<String> for DeviceChoice {
    type Error = anyhow::Error;
    fn try_from(s: String) -> Result<Self> {
        s.parse()
    }
}

impl From<DeviceChoice> for String {
    fn from(d: DeviceChoice) -> String {
        d.to_string()
    }
}

/// What libtorch's CUDA backend can do in this process.
#[derive(Clone, Debug)]
pub enum Cuda {
    Ready {
        devices: usize,
    },
    /// Why not, and what to do about it.
    Unavailable(String),
}

/// Loads the CUDA backend once and says what it sees.
pub fn cuda() -> &'static Cuda {
    static CUDA: OnceLock<Cuda> = OnceLock::new();
    CUDA.get_or_init(|| {
        if let Err(why) = load_cuda_backend() {
            return Cuda::Unavailable(why);
        }
        let devices = tch::Cuda::device_count().max(0) as usize;
        if devices == 0 || !tch::Cuda::is_available() {
            return Cuda::Unavailable(
                "libtorch's CUDA backend loaded, but it sees no GPU (no NVIDIA driver, or no device visible: \
                 check nvidia-smi and CUDA_VISIBLE_DEVICES)"
                    .into(),
            );
        }
        Cuda::Ready { devices }
    })
}

/// The libtorch library folder the binary was built against (see `build.rs`).
fn libtorch_lib() -> Option<&'static str> {
    option_env!("COS_GRF_LIBTORCH_LIB")
}

fn load_cuda_backend() -> std::result::Result<(), String> {
    let path = match libtorch_lib() {
        Some(dir) => format!("{dir}/libtorch_cuda.so"),
        None => "libtorch_cuda.so".to_string(),
    };
    let c_path = std::ffi::CString::new(path).map_err(|e| e.to_string())?;
    // SAFETY: dlopen with a valid C string; the handle is kept open for the process's lifetime
    // (libtorch registers its CUDA hooks from the library's static initialisers).
    let handle = unsafe { libc::dlopen(c_path.as_ptr(), libc::RTLD_NOW | libc::RTLD_GLOBAL) };
    if handle.is_null() {
        // SAFETY: dlerror returns a C string owned by libc, or null.
        let reason = unsafe {
            let e = libc::dlerror();
            if e.is_null() {
                "unknown error".to_string()
            } else {
                std::ffi::CStr::from_ptr(e).to_string_lossy().into_owned()
            }
        };
        return Err(format!(
            "libtorch's CUDA backend does not load ({reason}): the venv has the lean CPU install of torch; \
             `TORCH_INSTALL=full make setup` installs the GPU libraries (about 3 GB more)"
        ));
    }
    Ok(())
}

/// One line for `cos-grf doctor`.
pub fn describe() -> String {
    match cuda() {
        Cuda::Ready { devices } => format!(
            "{devices} CUDA device(s) (cuDNN {}); --device auto trains on cuda:0",
            if tch::Cuda::cudnn_is_available() { "available" } else { "missing" }
        ),
        Cuda::Unavailable(why) => format!("CPU only ({why}); --device auto trains on the CPU"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn device_names_parse_and_print_back() {
        for (text, choice) in [
            ("auto", DeviceChoice::Auto),
            ("cpu", DeviceChoice::Cpu),
            ("CPU", DeviceChoice::Cpu),
            ("cuda", DeviceChoice::Cuda(0)),
            ("cuda:1", DeviceChoice::Cuda(1)),
        ] {
            let parsed: DeviceChoice = text.parse().unwrap();
            assert_eq!(parsed, choice, "{text}");
            assert_eq!(parsed.to_string().parse::<DeviceChoice>().unwrap(), choice);
        }
        for bad in ["tpu", "cuda:", "cuda:x", "cuda:-1", ""] {
            let err = bad.parse::<DeviceChoice>().unwrap_err().to_string();
            assert!(err.contains("expected auto, cpu, cuda or cuda:N"), "{bad}: {err}");
        }
    }

    #[test]
    fn cpu_always_resolves_and_auto_falls_back_to_it_without_a_gpu() {
        assert_eq!(DeviceChoice::Cpu.resolve().unwrap(), Device::Cpu);
        match cuda() {
            Cuda::Ready { devices } => {
                assert_eq!(DeviceChoice::Auto.resolve().unwrap(), Device::Cuda(0));
                let err = DeviceChoice::Cuda(*devices).resolve().unwrap_err().to_string();
                assert!(err.contains("numbered from 0"), "{err}");
            }
            Cuda::Unavailable(why) => {
                assert_eq!(DeviceChoice::Auto.resolve().unwrap(), Device::Cpu);
                let err = DeviceChoice::Cuda(0).resolve().unwrap_err().to_string();
                assert!(err.contains(why.as_str()) && err.contains("--device cpu"), "{err}");
            }
        }
    }
}
