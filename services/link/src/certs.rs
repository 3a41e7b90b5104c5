//! A fleet's certificates for the link's mutual TLS: one CA, and per vehicle a certificate whose
//! common name is the vehicle's name (the identity the link's access control checks), usable as
//! both TLS server and client (every vehicle both listens and connects). ECDSA P-256 (rcgen + ring).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use rcgen::{
    BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair, KeyUsagePurpose,
};

use fastreg_messages::wire::valid_name;

fn write(path: &Path, text: &str, secret: bool) -> Result<()> {
    std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))?;
    if secret {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o600))
            .with_context(|| format!("chmod 600 {}", path.display()))?;
    }
    Ok(())
}

fn validity(p: &mut CertificateParams, days: u32) {
    let now = time::OffsetDateTime::now_utc();
    p.not_before = now - time::Duration::hours(1);
    p.not_after = now + time::Duration::days(i64::from(days));
}

/// Writes `DIR/ca.pem`, `DIR/ca.key` and, per vehicle, `DIR/<name>.pem` and `DIR/<name>.key`
/// (keys mode 0600). An existing CA in `DIR` is reused (adding a vehicle to a fleet); returns the
/// files written.
pub fn make(dir: &Path, vehicles: &[String], days: u32) -> Result<Vec<PathBuf>> {
    for v in vehicles {
        if !valid_name(v) {
            bail!("vehicle `{v}`: expected 1-31 of [a-z0-9_-]");
        }
    }
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let (ca_pem, ca_key_pem) = (dir.join("ca.pem"), dir.join("ca.key"));
    let mut written = Vec::new();
    let issuer = if ca_pem.is_file() && ca_key_pem.is_file() {
        let key_text = std::fs::read_to_string(&ca_key_pem).with_context(|| format!("{}", ca_key_pem.display()))?;
        let key =
            KeyPair::from_pem(&key_text).with_context(|| format!("{}: not a private key", ca_key_pem.display()))?;
        let cert_text = std::fs::read_to_string(&ca_pem).with_context(|| format!("{}", ca_pem.display()))?;
        Issuer::from_ca_cert_pem(&cert_text, key)
            .with_context(|| format!("{}: not a CA certificate", ca_pem.display()))?
    } else {
        let key = KeyPair::generate().context("generating the CA key")?;
        let mut params = CertificateParams::new(Vec::<String>::new()).context("CA parameters")?;
        params.distinguished_name.push(DnType::CommonName, "fastreg fleet CA");
        params.is_ca = IsCa::Ca(BasicConstraints::Constrained(0));
        params.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
        validity(&mut params, days);
        let cert = params.self_signed(&key).context("self-signing the CA")?;
        write(&ca_pem, &cert.pem(), false)?;
        write(&ca_key_pem, &key.serialize_pem(), true)?;
        written.extend([ca_pem.clone(), ca_key_pem.clone()]);
        Issuer::new(params, key)
    };
    for v in vehicles {
        let key = KeyPair::generate().context("generating a vehicle key")?;
        let mut p = CertificateParams::new(vec![v.clone(), "localhost".into()]).context("parameters")?;
        p.subject_alt_names.push(rcgen::SanType::IpAddress(std::net::IpAddr::V4(std::net::Ipv4Addr::LOCALHOST)));
        p.distinguished_name.push(DnType::CommonName, v.as_str());
        p.key_usages = vec![KeyUsagePurpose::DigitalSignature];
        p.extended_key_usages = vec![ExtendedKeyUsagePurpose::ServerAuth, ExtendedKeyUsagePurpose::ClientAuth];
        validity(&mut p, days);
        let cert = p.signed_by(&key, &issuer).with_context(|| format!("signing {v}'s certificate"))?;
        let (c, k) = (dir.join(format!("{v}.pem")), dir.join(format!("{v}.key")));
        write(&c, &cert.pem(), false)?;
        write(&k, &key.serialize_pem(), true)?;
        written.extend([c, k]);
    }
    Ok(written)
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_fleet_gets_a_ca_and_one_certificate_per_vehicle_and_the_ca_is_reused() {
        let d = std::env::temp_dir().join(format!("fastreg-certs-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        let w = super::make(&d, &["veh-a".into(), "veh-b".into()], 30).expect("certs");
        assert_eq!(w.len(), 6);
        let ca = std::fs::read_to_string(d.join("ca.pem")).expect("ca");
        assert!(ca.starts_with("-----BEGIN CERTIFICATE-----"));
        // adding a vehicle later keeps the CA
        let w2 = super::make(&d, &["veh-c".into()], 30).expect("more");
        assert_eq!(w2.len(), 2);
        assert_eq!(std::fs::read_to_string(d.join("ca.pem")).expect("ca"), ca);
        assert!(super::make(&d, &["Bad".into()], 30).is_err());
        let _ = std::fs::remove_dir_all(&d);
    }
}
