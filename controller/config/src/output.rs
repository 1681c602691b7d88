//! `[output]`: where the controller sends the car's command besides iceoryx2.

use super::{ConfigError, invalid};
use serde::Deserialize;

/// The controller's output adapters (`docs/output.md`).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OutputConfig {
    /// `host:port` the car's command datagram (`shm_types::car_wire`) goes to every cycle;
    /// empty = off (the default: iceoryx2 only).
    pub udp: String,
    /// Local address the datagrams are sent from (`ip:port`; port 0 = any).
    pub bind: String,
}

impl Default for OutputConfig {
    fn default() -> Self {
        Self {
            udp: String::new(),
            bind: "0.0.0.0:0".to_string(),
        }
    }
}

impl OutputConfig {
    /// Whether the UDP output is on.
    pub fn udp_enabled(&self) -> bool {
        !self.udp.is_empty()
    }

    pub(crate) fn validate(&self) -> Result<(), ConfigError> {
        if self.udp_enabled()
            && let Err(why) = check_host_port(&self.udp)
        {
            return Err(invalid(
                "output.udp",
                format!("{:?}", self.udp),
                &format!(
                    "host:port, such as \"192.168.1.20:5005\" or \"[fe80::1]:5005\", or empty for off ({why})"
                ),
            ));
        }
        if self.bind.parse::<std::net::SocketAddr>().is_err() {
            return Err(invalid(
                "output.bind",
                format!("{:?}", self.bind),
                "an IP socket address such as \"0.0.0.0:0\"",
            ));
        }
        Ok(())
    }
}

/// Checks the form `host:port` (a name or an IPv4 address, or an IPv6 address in
/// brackets; a port in 1..=65535). Whether the name resolves is checked at start-up.
fn check_host_port(s: &str) -> Result<(), String> {
    if s.chars().any(|c| c.is_whitespace() || c.is_control()) {
        return Err("whitespace or control characters".into());
    }
    let Some((host, port)) = s.rsplit_once(':') else {
        return Err("no port".into());
    };
    if host.is_empty() {
        return Err("no host".into());
    }
    if let Some(v6) = host.strip_prefix('[') {
        let Some(addr) = v6.strip_suffix(']') else {
            return Err("an IPv6 host without its closing ']'".into());
        };
        if addr.parse::<std::net::Ipv6Addr>().is_err() {
            return Err(format!("{addr:?} is not an IPv6 address"));
        }
    } else if host.contains([':', '[', ']']) {
        return Err("an IPv6 host must be in brackets".into());
    }
    match port.parse::<u16>() {
        Ok(p) if p > 0 => Ok(()),
        _ => Err(format!("port {port:?} is not in 1..=65535")),
    }
}
