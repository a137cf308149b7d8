//! Where tensors live: the one parser of the `--device` flag (trainer and server alike) and the one name of a
//! device as manifests and logs record it.
use tch::Device;

/// `cpu`, `cuda` (the first GPU; refused when this build or machine has none) or `auto` (a GPU if there is one).
pub fn parse(name: &str) -> Result<Device, String> {
    match name {
        "auto" => Ok(Device::cuda_if_available()),
        "cpu" => Ok(Device::Cpu),
        "cuda" if tch::Cuda::is_available() => Ok(Device::Cuda(0)),
        "cuda" => Err("--device cuda: CUDA is not available to this build on this machine".into()),
        other => Err(format!("--device {other:?}: expected cpu, cuda or auto")),
    }
}

/// `cpu`, `cuda:0`, ...: how a manifest records the device a model was trained on.
pub fn name(device: Device) -> String {
    match device {
        Device::Cpu => "cpu".into(),
        Device::Cuda(i) => format!("cuda:{i}"),
        other => format!("{other:?}").to_lowercase(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_and_refusals() {
        assert_eq!(parse("cpu"), Ok(Device::Cpu));
        assert_eq!(name(Device::Cpu), "cpu");
        assert_eq!(name(Device::Cuda(1)), "cuda:1");
        assert!(parse("gpu")
            .unwrap_err()
            .contains("expected cpu, cuda or auto"));
        if !tch::Cuda::is_available() {
            assert!(parse("cuda").is_err());
            assert_eq!(parse("auto"), Ok(Device::Cpu));
        }
    }
}
