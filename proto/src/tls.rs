//! TLS (rustls, through tonic) for every gRPC server and client of the project: the server's
//! certificate and key from PEM files, the client's trusted CA from a PEM file. Every error
//! names the file and what is wrong with it. `deploy/make-test-cert.sh` makes a test CA and a
//! server certificate for `localhost`, `127.0.0.1` and the compose service name `learner`.

use std::path::Path;
use std::time::Duration;

use tonic::transport::{Certificate, ClientTlsConfig, Endpoint, Identity, ServerTlsConfig};

fn read(path: &Path, what: &str) -> Result<Vec<u8>, String> {
    let bytes = std::fs::read(path).map_err(|e| format!("cannot read the {what} {}: {e}", path.display()))?;
    if !String::from_utf8_lossy(&bytes).contains("-----BEGIN ") {
        return Err(format!("the {what} {} is not PEM (no -----BEGIN line)", path.display()));
    }
    Ok(bytes)
}

/// A server's TLS settings from its certificate chain and private key (PEM files).
pub fn server_config(cert: &Path, key: &Path) -> Result<ServerTlsConfig, String> {
    let identity = Identity::from_pem(read(cert, "TLS certificate")?, read(key, "TLS private key")?);
    Ok(ServerTlsConfig::new().identity(identity).timeout(Duration::from_secs(10)))
}

/// Checks that the certificate and key make a usable server identity (so a bad pair fails at
/// start, with the files named, rather than at the first handshake).
pub fn check_server_config(cfg: ServerTlsConfig, cert: &Path, key: &Path) -> Result<ServerTlsConfig, String> {
    tonic::transport::Server::builder()
        .tls_config(cfg.clone())
        .map_err(|e| format!("TLS certificate {} with key {} is not usable: {e}", cert.display(), key.display()))?;
    Ok(cfg)
}

/// Client TLS settings trusting the CA in `ca` (PEM); `domain` overrides the name checked
/// against the server's certificate (default: the host of the address).
pub fn client_config(ca: &Path, domain: Option<&str>) -> Result<ClientTlsConfig, String> {
    let mut cfg = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(read(ca, "TLS CA certificate")?));
    if let Some(d) = domain {
        cfg = cfg.domain_name(d);
    }
    Ok(cfg)
}

/// An endpoint for `url`, with `tls` when given. The scheme must agree: `https://` with TLS,
/// `http://` without, so a typo cannot silently send in the clear.
pub fn endpoint(url: &str, tls: Option<&ClientTlsConfig>) -> Result<Endpoint, String> {
    let e = Endpoint::from_shared(url.to_string()).map_err(|e| format!("bad address {url:?}: {e}"))?;
    match (tls, url.starts_with("https://")) {
        (Some(t), true) => e.tls_config(t.clone()).map_err(|err| format!("TLS for {url}: {err}")),
        (None, false) => Ok(e),
        (Some(_), false) => Err(format!("{url} is plaintext (http://) but a TLS CA was given; use https://")),
        (None, true) => Err(format!("{url} asks for TLS (https://); give the CA to trust with --tls-ca FILE")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn missing_or_non_pem_files_are_named() {
        let dir = std::env::temp_dir().join(format!("crl-tls-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let junk = dir.join("junk.pem");
        std::fs::write(&junk, "not a certificate").unwrap();
        let err = client_config(&dir.join("absent.pem"), None).unwrap_err();
        assert!(err.contains("absent.pem") && err.contains("cannot read"), "{err}");
        let err = server_config(&junk, &junk).unwrap_err();
        assert!(err.contains("junk.pem") && err.contains("not PEM"), "{err}");
    }

    #[test]
    fn scheme_and_tls_must_agree() {
        let t = ClientTlsConfig::new();
        assert!(endpoint("http://127.0.0.1:1", None).is_ok());
        assert!(endpoint("https://127.0.0.1:1", Some(&t)).is_ok());
        assert!(endpoint("http://127.0.0.1:1", Some(&t)).unwrap_err().contains("use https://"));
        assert!(endpoint("https://127.0.0.1:1", None).unwrap_err().contains("--tls-ca"));
        assert!(endpoint("not a url", None).unwrap_err().contains("bad address"));
    }
}
