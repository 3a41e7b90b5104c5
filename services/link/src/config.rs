//! The link's configuration (`deploy/two-vehicles/<vehicle>/link.toml`): who this vehicle is, which
//! local agents it sends, which peers it accepts and where their agents enter the local bus, and the
//! zenoh endpoints and certificates. Unknown keys are refused; relative paths are relative to the
//! file.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use serde::Deserialize;

use fastreg_messages::wire::{Precision, valid_name};

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LinkConfig {
    /// This vehicle's name: `[a-z0-9_-]{1,31}`, the common name of its certificate.
    pub vehicle: String,
    /// Local agents whose features are sent to the peers.
    pub export: Vec<u32>,
    /// Frames older than this on arrival (sensor-to-arrival on the offset-corrected clock) are
    /// dropped (ms).
    #[serde(default = "default_max_age_ms")]
    pub max_age_ms: f64,
    /// Features on the wire: `f16` (default) or `f32` (lossless).
    #[serde(default)]
    pub precision: Precision,
    /// Period of the clock-exchange hellos (ms).
    #[serde(default = "default_hello_ms")]
    pub hello_ms: u64,
    /// A peer silent for this long is shown as not alive (s).
    #[serde(default = "default_alive_s")]
    pub alive_s: f64,
    /// zenoh endpoints this vehicle listens on (e.g. `tls/0.0.0.0:7447`).
    #[serde(default)]
    pub listen: Vec<String>,
    /// zenoh endpoints of peers to connect to (retried forever with backoff while unreachable).
    #[serde(default)]
    pub connect: Vec<String>,
    /// Mutual TLS: the fleet CA and this vehicle's certificate and key (`fastreg link-certs`).
    pub tls: Option<TlsFiles>,
    /// Plain TCP without TLS or access control, for a bench on one machine only; refused unless set.
    #[serde(default)]
    pub allow_plaintext: bool,
    #[serde(rename = "peer", default)]
    pub peers: Vec<PeerConfig>,
}

fn default_max_age_ms() -> f64 {
    500.0
}
fn default_hello_ms() -> u64 {
    500
}
fn default_alive_s() -> f64 {
    2.0
}

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TlsFiles {
    pub ca: PathBuf,
    pub cert: PathBuf,
    pub key: PathBuf,
}

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PeerConfig {
    /// The peer's vehicle name (the common name its certificate must carry).
    pub name: String,
    /// Its agents accepted, and the local agent id each one becomes.
    pub agents: Vec<AgentMap>,
}

#[derive(Clone, Copy, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AgentMap {
    pub remote: u32,
    pub local: u32,
}

impl LinkConfig {
    /// A configuration with the defaults, mutual TLS from a `fastreg link-certs` folder
    /// (`ca.pem`, `<vehicle>.pem`, `<vehicle>.key`), and no endpoints, exports or peers yet.
    pub fn with_fleet_certs(vehicle: &str, certs: &Path) -> Self {
        Self {
            vehicle: vehicle.into(),
            export: Vec::new(),
            max_age_ms: default_max_age_ms(),
            precision: Precision::default(),
            hello_ms: default_hello_ms(),
            alive_s: default_alive_s(),
            listen: Vec::new(),
            connect: Vec::new(),
            tls: Some(TlsFiles {
                ca: certs.join("ca.pem"),
                cert: certs.join(format!("{vehicle}.pem")),
                key: certs.join(format!("{vehicle}.key")),
            }),
            allow_plaintext: false,
            peers: Vec::new(),
        }
    }

    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        Self::from_toml(path, &text)
    }

    /// A link configuration's text; `path` names it in errors and anchors its relative paths.
    pub fn from_toml(path: &Path, text: &str) -> Result<Self> {
        let mut c: Self = toml::from_str(text).with_context(|| format!("{}", path.display()))?;
        let dir = path.parent().unwrap_or(Path::new("."));
        if let Some(t) = &mut c.tls {
            for p in [&mut t.ca, &mut t.cert, &mut t.key] {
                if p.is_relative() {
                    *p = dir.join(&*p);
                }
            }
        }
        c.validate().with_context(|| format!("{}", path.display()))?;
        Ok(c)
    }

    pub fn validate(&self) -> Result<()> {
        if !valid_name(&self.vehicle) {
            bail!("vehicle `{}`: expected 1-31 of [a-z0-9_-]", self.vehicle);
        }
        if self.tls.is_none() && !self.allow_plaintext {
            bail!("no [tls] section: the link needs mutual TLS (or allow_plaintext = true for a local bench)");
        }
        if !(self.max_age_ms > 0.0 && self.max_age_ms.is_finite()) {
            bail!("max_age_ms {}: expected > 0", self.max_age_ms);
        }
        if self.peers.len() > fastreg_messages::MAX_LINK_PEERS {
            bail!("{} peers; at most {}", self.peers.len(), fastreg_messages::MAX_LINK_PEERS);
        }
        let mut names = BTreeSet::new();
        let mut locals: BTreeSet<u32> = self.export.iter().copied().collect();
        if locals.len() != self.export.len() {
            bail!("export lists an agent twice");
        }
        for p in &self.peers {
            if !valid_name(&p.name) || p.name == self.vehicle {
                bail!("peer `{}`: a valid name other than this vehicle's", p.name);
            }
            if !names.insert(p.name.as_str()) {
                bail!("peer `{}` is listed twice", p.name);
            }
            for m in &p.agents {
                if !locals.insert(m.local) {
                    bail!("local agent {} is used twice (an export or another peer's agent)", m.local);
                }
            }
        }
        Ok(())
    }

    /// The local agent a peer's agent becomes, if configured.
    pub fn local_agent(&self, peer: &str, remote: u32) -> Option<u32> {
        self.peers.iter().find(|p| p.name == peer)?.agents.iter().find(|m| m.remote == remote).map(|m| m.local)
    }

    /// The zenoh configuration: peer mode, no scouting (peers are configured, not discovered), the
    /// endpoints, mutual TLS, and access control that lets each configured peer publish only under
    /// its own name (its certificate's common name), and nobody else anything.
    pub fn zenoh_json(&self) -> Result<String> {
        use serde_json::json;
        let mut z = json!({
            "mode": "peer",
            "listen": { "endpoints": self.listen },
            "connect": {
                "endpoints": self.connect,
                "timeout_ms": -1, // with exit_on_failure false: keep retrying in the background
                "exit_on_failure": false,
                "retry": { "period_init_ms": 250, "period_max_ms": 2000, "period_increase_factor": 2 }
            },
            "scouting": { "multicast": { "enabled": false }, "gossip": { "enabled": false } },
            // zenoh reassembles fragmented messages before this process sees them: cap that at
            // 2 MiB (a frame is at most `wire::MAX_FRAME`, ~1.07 MB) instead of zenoh's 1 GiB
            "transport": { "link": { "rx": { "max_message_size": crate::ZENOH_MAX_MESSAGE } } },
        });
        if let Some(t) = &self.tls {
            for f in [&t.ca, &t.cert, &t.key] {
                if !f.is_file() {
                    bail!("{}: no such file (make certificates with `fastreg link-certs`)", f.display());
                }
            }
            let s = |p: &PathBuf| p.display().to_string();
            z["transport"]["link"]["tls"] = json!({
                "root_ca_certificate": s(&t.ca),
                "listen_private_key": s(&t.key),
                "listen_certificate": s(&t.cert),
                "connect_private_key": s(&t.key),
                "connect_certificate": s(&t.cert),
                "enable_mtls": true,
                // peers are addressed by IP; identity is the CA-signed certificate's CN (access control)
                "verify_name_on_connect": false,
                "close_link_on_expiration": true,
            });
            let fleet: Vec<&str> = self.peers.iter().map(|p| p.name.as_str()).collect();
            let mut rules = vec![
                json!({ "id": "subscribe", "messages": ["declare_subscriber"], "flows": ["egress", "ingress"],
                        "permission": "allow", "key_exprs": [format!("{}/**", crate::KEY_ROOT)] }),
                json!({ "id": "send-own", "messages": ["put"], "flows": ["egress"], "permission": "allow",
                        "key_exprs": [format!("{}/{}/**", crate::KEY_ROOT, self.vehicle)] }),
            ];
            let mut subjects = vec![json!({ "id": "fleet", "cert_common_names": fleet })];
            let mut policies = vec![json!({ "rules": ["subscribe", "send-own"], "subjects": ["fleet"] })];
            for (i, p) in self.peers.iter().enumerate() {
                rules.push(json!({ "id": format!("recv-{i}"), "messages": ["put"], "flows": ["ingress"],
                    "permission": "allow", "key_exprs": [format!("{}/{}/**", crate::KEY_ROOT, p.name)] }));
                subjects.push(json!({ "id": format!("peer-{i}"), "cert_common_names": [p.name] }));
                policies.push(json!({ "rules": [format!("recv-{i}")], "subjects": [format!("peer-{i}")] }));
            }
            if !fleet.is_empty() {
                z["access_control"] = json!({
                    "enabled": true, "default_permission": "deny",
                    "rules": rules, "subjects": subjects, "policies": policies,
                });
            }
        }
        Ok(z.to_string())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(s: &str) -> Result<LinkConfig> {
        let c: LinkConfig = toml::from_str(s)?;
        c.validate()?;
        Ok(c)
    }

    #[test]
    fn a_vehicle_file_parses_and_maps_agents() {
        let c = parse(
            r#"vehicle = "veh-a"
export = [0]
allow_plaintext = true
listen = ["tcp/127.0.0.1:7447"]
[[peer]]
name = "veh-b"
agents = [{ remote = 0, local = 10 }, { remote = 1, local = 11 }]
"#,
        )
        .expect("valid");
        assert_eq!(c.local_agent("veh-b", 1), Some(11));
        assert_eq!(c.local_agent("veh-b", 2), None);
        assert_eq!(c.local_agent("veh-c", 0), None);
        assert_eq!(c.precision, Precision::F16);
        let z: serde_json::Value = serde_json::from_str(&c.zenoh_json().expect("json")).expect("json");
        assert_eq!(z["mode"], "peer");
        assert_eq!(z["transport"]["link"]["rx"]["max_message_size"], crate::ZENOH_MAX_MESSAGE);
    }

    #[test]
    fn mistakes_are_refused_with_the_reason() {
        let base = "vehicle = \"a\"\nexport = [0]\n";
        let e = |s: &str| format!("{:#}", parse(s).expect_err("refused"));
        assert!(e(base).contains("mutual TLS"));
        assert!(e(&format!("{base}allow_plaintext = true\ncolour = 1\n")).contains("unknown field"));
        let dup =
            format!("{base}allow_plaintext = true\n[[peer]]\nname = \"b\"\nagents = [{{ remote = 0, local = 0 }}]\n");
        assert!(e(&dup).contains("used twice"));
        assert!(e("vehicle = \"A B\"\nexport = []\nallow_plaintext = true\n").contains("vehicle"));
    }
}
