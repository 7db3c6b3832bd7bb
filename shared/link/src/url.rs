//! Link URLs as autopilot users write them: `udpin:0.0.0.0:14540`, `udpout:HOST:PORT`,
//! `tcpout:HOST:PORT`, `tcpin:ADDR:PORT`, `serial:DEVICE:BAUD`.

use std::fmt;
use std::str::FromStr;

/// Where and how the link talks to the autopilot.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LinkUrl {
    /// Listen on `bind`; replies go to the last sender.
    UdpIn { bind: String },
    /// Send to `peer` from an ephemeral port and receive its replies.
    UdpOut { peer: String },
    /// Connect to `peer`; re-connect when the connection is lost.
    TcpOut { peer: String },
    /// Listen on `bind` and serve one client at a time (a new client replaces the old).
    TcpIn { bind: String },
    /// A serial device at a baud rate.
    Serial { device: String, baud: u32 },
}

/// Everything that can go wrong opening or using a link; each message names the URL.
#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    #[error("link URL {url:?}: {reason}")]
    Url { url: String, reason: String },
    #[error("link {url}: {source}")]
    Io {
        url: String,
        #[source]
        source: std::io::Error,
    },
    #[error("link {url}: serial port: {reason}")]
    Serial { url: String, reason: String },
}

const SCHEMES: &str = "udpin, udpout, tcpout, tcpin, serial";

impl FromStr for LinkUrl {
    type Err = LinkError;

    fn from_str(text: &str) -> Result<Self, Self::Err> {
        let fail = |reason: String| LinkError::Url {
            url: text.to_string(),
            reason,
        };
        let Some((scheme, rest)) = text.split_once(':') else {
            return Err(fail(format!(
                "expected SCHEME:ADDRESS with a scheme of {SCHEMES}"
            )));
        };
        match scheme {
            "udpin" => Ok(LinkUrl::UdpIn {
                bind: host_port(rest, true).map_err(fail)?,
            }),
            "udpout" => Ok(LinkUrl::UdpOut {
                peer: host_port(rest, false).map_err(fail)?,
            }),
            "tcpout" => Ok(LinkUrl::TcpOut {
                peer: host_port(rest, false).map_err(fail)?,
            }),
            "tcpin" => Ok(LinkUrl::TcpIn {
                bind: host_port(rest, true).map_err(fail)?,
            }),
            "serial" => {
                // Device paths may contain ':', so the baud follows the last one.
                let Some((device, baud)) = rest.rsplit_once(':') else {
                    return Err(fail("expected serial:DEVICE:BAUD".to_string()));
                };
                if device.is_empty() {
                    return Err(fail("missing serial device".to_string()));
                }
                let baud: u32 = baud
                    .parse()
                    .map_err(|_| fail(format!("baud {baud:?} is not a number")))?;
                if baud == 0 {
                    return Err(fail("baud must be positive".to_string()));
                }
                Ok(LinkUrl::Serial {
                    device: device.to_string(),
                    baud,
                })
            }
            other => Err(fail(format!("unknown scheme {other:?} (known: {SCHEMES})"))),
        }
    }
}

/// Checks `HOST:PORT` (IPv6 hosts in brackets) and returns it unchanged. Port 0 ("any free
/// port", see `Link::local_addr`) only makes sense to listen on.
fn host_port(text: &str, listen: bool) -> Result<String, String> {
    let Some((host, port)) = text.rsplit_once(':') else {
        return Err(format!("expected HOST:PORT, got {text:?}"));
    };
    if host.is_empty() || host == "[]" {
        return Err("missing host".to_string());
    }
    if host.contains(':') && !(host.starts_with('[') && host.ends_with(']')) {
        return Err(format!("IPv6 host {host:?} must be in brackets"));
    }
    match port.parse::<u16>() {
        Ok(0) if !listen => Err(format!("bad port {port:?} (expected 1-65535)")),
        Ok(_) => Ok(text.to_string()),
        Err(_) => Err(format!("bad port {port:?} (expected 1-65535)")),
    }
}

impl fmt::Display for LinkUrl {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            LinkUrl::UdpIn { bind } => write!(f, "udpin:{bind}"),
            LinkUrl::UdpOut { peer } => write!(f, "udpout:{peer}"),
            LinkUrl::TcpOut { peer } => write!(f, "tcpout:{peer}"),
            LinkUrl::TcpIn { bind } => write!(f, "tcpin:{bind}"),
            LinkUrl::Serial { device, baud } => write!(f, "serial:{device}:{baud}"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> LinkUrl {
        match text.parse::<LinkUrl>() {
            Ok(url) => url,
            Err(e) => panic!("{text}: {e}"),
        }
    }

    fn error(text: &str) -> String {
        match text.parse::<LinkUrl>() {
            Ok(url) => panic!("{text} parsed as {url:?}"),
            Err(e) => e.to_string(),
        }
    }

    #[test]
    fn parses_every_scheme_and_round_trips() {
        let cases = [
            (
                "udpin:0.0.0.0:14540",
                LinkUrl::UdpIn {
                    bind: "0.0.0.0:14540".into(),
                },
            ),
            (
                "udpout:127.0.0.1:14550",
                LinkUrl::UdpOut {
                    peer: "127.0.0.1:14550".into(),
                },
            ),
            (
                "tcpout:localhost:5760",
                LinkUrl::TcpOut {
                    peer: "localhost:5760".into(),
                },
            ),
            (
                "tcpin:[::1]:5760",
                LinkUrl::TcpIn {
                    bind: "[::1]:5760".into(),
                },
            ),
            (
                "serial:/dev/ttyACM0:921600",
                LinkUrl::Serial {
                    device: "/dev/ttyACM0".into(),
                    baud: 921_600,
                },
            ),
        ];
        for (text, want) in cases {
            let url = parse(text);
            assert_eq!(url, want, "{text}");
            assert_eq!(url.to_string(), text);
            assert_eq!(parse(&url.to_string()), url);
        }
    }

    #[test]
    fn errors_name_the_text_and_the_problem() {
        let e = error("udpin:0.0.0.0:99999");
        assert!(
            e.contains("udpin:0.0.0.0:99999") && e.contains("bad port"),
            "{e}"
        );
        let e = error("udpout:127.0.0.1:0");
        assert!(e.contains("bad port \"0\""), "{e}");
        assert!("udpin:127.0.0.1:0".parse::<LinkUrl>().is_ok());
        let e = error("udpout:127.0.0.1:x");
        assert!(e.contains("bad port \"x\""), "{e}");
        let e = error("tcpout::5760");
        assert!(e.contains("missing host"), "{e}");
        let e = error("tcpin:5760");
        assert!(e.contains("HOST:PORT"), "{e}");
        let e = error("serial:/dev/ttyUSB0:fast");
        assert!(e.contains("baud \"fast\" is not a number"), "{e}");
        let e = error("serial::57600");
        assert!(e.contains("missing serial device"), "{e}");
        let e = error("udp:127.0.0.1:14540");
        assert!(
            e.contains("unknown scheme \"udp\"") && e.contains("tcpout"),
            "{e}"
        );
        let e = error("14540");
        assert!(e.contains("SCHEME:ADDRESS"), "{e}");
        let e = error("udpin:::1:14540");
        assert!(e.contains("brackets"), "{e}");
    }
}
