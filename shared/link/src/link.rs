//! The link to the autopilot over std sockets or a serial port.
//!
//! A peer going away is not an error: TCP out re-connects, TCP in waits for the next client,
//! a lost serial port is re-opened, UDP simply waits for datagrams. All of that happens inside
//! `recv`, which returns `Ok(None)` meanwhile; sends are dropped while there is nobody to send
//! to.

use std::collections::VecDeque;
use std::io::{self, ErrorKind, Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream, ToSocketAddrs, UdpSocket};
use std::thread;
use std::time::{Duration, Instant};

use mavlink::{MAVLinkV2MessageRaw, MavHeader};

use crate::Message;
use crate::framer::{Framer, LinkCounters, Received};
use crate::url::{LinkError, LinkUrl};

/// Spacing of re-connection attempts (TCP out, serial).
const RETRY: Duration = Duration::from_millis(500);
/// A send that cannot complete within this time drops the connection rather than stall.
const WRITE_TIMEOUT: Duration = Duration::from_millis(500);
/// How often a TCP-in link looks for a new client while it waits for data.
const ACCEPT_POLL: Duration = Duration::from_millis(20);
/// Socket timeouts of zero mean "block forever" to the OS: the shortest wait is this.
const MIN_WAIT: Duration = Duration::from_micros(1);

enum Transport {
    UdpIn {
        socket: UdpSocket,
        peer: Option<SocketAddr>,
    },
    UdpOut {
        socket: UdpSocket,
        peer: SocketAddr,
    },
    TcpOut {
        peer: Vec<SocketAddr>,
        stream: Option<TcpStream>,
        next_attempt: Instant,
    },
    TcpIn {
        listener: TcpListener,
        stream: Option<TcpStream>,
    },
    Serial {
        device: String,
        baud: u32,
        port: Option<Box<dyn serialport::SerialPort>>,
        next_attempt: Instant,
    },
}

/// A MAVLink link: MAVLink 2 out with our ids and sequence, MAVLink 1 or 2 in, counted.
pub struct Link {
    url: LinkUrl,
    system_id: u8,
    component_id: u8,
    sequence: u8,
    transport: Transport,
    framer: Framer,
    pending: VecDeque<Received>,
    bytes_out: u64,
    read_buf: Vec<u8>,
}

impl std::fmt::Debug for Link {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Link")
            .field("url", &self.url)
            .field("system_id", &self.system_id)
            .field("component_id", &self.component_id)
            .field("counters", &self.counters())
            .finish_non_exhaustive()
    }
}

/// What a read attempt came to.
enum ReadOutcome {
    Data(usize),
    Nothing,
    Lost,
}

fn is_timeout(e: &io::Error) -> bool {
    matches!(
        e.kind(),
        ErrorKind::WouldBlock | ErrorKind::TimedOut | ErrorKind::Interrupted
    )
}

/// Errors after which a stream is gone (the peer closed, reset or vanished).
fn is_lost(e: &io::Error) -> bool {
    !is_timeout(e)
}

/// ICMP "port unreachable" surfaces on UDP sockets as these; the peer is just not there yet.
fn is_udp_transient(e: &io::Error) -> bool {
    is_timeout(e)
        || matches!(
            e.kind(),
            ErrorKind::ConnectionRefused | ErrorKind::ConnectionReset
        )
}

fn resolve(url: &LinkUrl, address: &str) -> Result<Vec<SocketAddr>, LinkError> {
    let addrs: Vec<SocketAddr> = address
        .to_socket_addrs()
        .map_err(|e| LinkError::Url {
            url: url.to_string(),
            reason: format!("cannot resolve {address:?}: {e}"),
        })?
        .collect();
    if addrs.is_empty() {
        return Err(LinkError::Url {
            url: url.to_string(),
            reason: format!("{address:?} resolves to no address"),
        });
    }
    Ok(addrs)
}

/// One connection attempt per address, each waiting at most `wait` (at least a few
/// milliseconds: a shorter wait would fail even on loopback).
fn connect(peer: &[SocketAddr], wait: Duration) -> Option<TcpStream> {
    let wait = wait.clamp(Duration::from_millis(5), RETRY);
    peer.iter().find_map(|addr| {
        let stream = TcpStream::connect_timeout(addr, wait).ok()?;
        // Setpoints are small and periodic: send each at once.
        stream.set_nodelay(true).ok()?;
        stream.set_write_timeout(Some(WRITE_TIMEOUT)).ok()?;
        Some(stream)
    })
}

fn open_serial(
    device: &str,
    baud: u32,
) -> Result<Box<dyn serialport::SerialPort>, serialport::Error> {
    serialport::new(device, baud)
        .timeout(Duration::from_millis(10))
        .open()
}

impl Link {
    /// Opens the link. Errors are for addresses that cannot work (unresolvable, cannot bind,
    /// serial device that will not open); a TCP peer that is not up yet is retried instead.
    pub fn open(url: &LinkUrl, system_id: u8, component_id: u8) -> Result<Link, LinkError> {
        let io_err = |source: io::Error| LinkError::Io {
            url: url.to_string(),
            source,
        };
        let transport = match url {
            LinkUrl::UdpIn { bind } => Transport::UdpIn {
                socket: UdpSocket::bind(bind.as_str()).map_err(io_err)?,
                peer: None,
            },
            LinkUrl::UdpOut { peer } => {
                let peer = resolve(url, peer)?[0];
                let any: SocketAddr = if peer.is_ipv4() {
                    ([0, 0, 0, 0], 0).into()
                } else {
                    ([0u16; 8], 0).into()
                };
                Transport::UdpOut {
                    socket: UdpSocket::bind(any).map_err(io_err)?,
                    peer,
                }
            }
            LinkUrl::TcpOut { peer } => {
                let peer = resolve(url, peer)?;
                let stream = connect(&peer, RETRY);
                Transport::TcpOut {
                    peer,
                    stream,
                    next_attempt: Instant::now() + RETRY,
                }
            }
            LinkUrl::TcpIn { bind } => {
                let listener = TcpListener::bind(bind.as_str()).map_err(io_err)?;
                listener.set_nonblocking(true).map_err(io_err)?;
                Transport::TcpIn {
                    listener,
                    stream: None,
                }
            }
            LinkUrl::Serial { device, baud } => Transport::Serial {
                device: device.clone(),
                baud: *baud,
                port: Some(open_serial(device, *baud).map_err(|e| LinkError::Serial {
                    url: url.to_string(),
                    reason: e.to_string(),
                })?),
                next_attempt: Instant::now(),
            },
        };
        Ok(Link {
            url: url.clone(),
            system_id,
            component_id,
            sequence: 0,
            transport,
            framer: Framer::new(),
            pending: VecDeque::new(),
            bytes_out: 0,
            read_buf: vec![0; 65_536],
        })
    }

    pub fn url(&self) -> &LinkUrl {
        &self.url
    }

    /// The local socket address (the port chosen for a `:0` bind); `None` on serial links
    /// and on TCP out while not connected.
    pub fn local_addr(&self) -> Option<SocketAddr> {
        match &self.transport {
            Transport::UdpIn { socket, .. } | Transport::UdpOut { socket, .. } => {
                socket.local_addr().ok()
            }
            Transport::TcpOut { stream, .. } => stream.as_ref()?.local_addr().ok(),
            Transport::TcpIn { listener, .. } => listener.local_addr().ok(),
            Transport::Serial { .. } => None,
        }
    }

    /// What the link has seen and sent so far.
    pub fn counters(&self) -> LinkCounters {
        LinkCounters {
            bytes_out: self.bytes_out,
            ..self.framer.counters()
        }
    }

    /// Sends `message` as MAVLink 2 with our system and component id and the next sequence
    /// number. Dropped (not an error) while there is no peer.
    pub fn send(&mut self, message: &Message) -> Result<(), LinkError> {
        let header = MavHeader {
            system_id: u32::from(self.system_id),
            component_id: self.component_id,
            sequence: self.sequence,
        };
        let mut raw = MAVLinkV2MessageRaw::new();
        raw.serialize_message(header, message);
        if self.write(raw.raw_bytes())? {
            self.sequence = self.sequence.wrapping_add(1);
        }
        Ok(())
    }

    /// Sends bytes as they are (one datagram on UDP), e.g. to inject faults.
    pub fn send_raw(&mut self, bytes: &[u8]) -> Result<(), LinkError> {
        self.write(bytes).map(|_| ())
    }

    /// Waits up to `timeout` for one decoded frame; `Ok(None)` on timeout (or while a TCP
    /// link is re-connecting). A peer going away is not an error: it is retried.
    pub fn recv(&mut self, timeout: Duration) -> Result<Option<Received>, LinkError> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(received) = self.pending.pop_front() {
                return Ok(Some(received));
            }
            self.read_once(deadline.saturating_duration_since(Instant::now()))?;
            if self.pending.is_empty() && Instant::now() >= deadline {
                return Ok(None);
            }
        }
    }

    /// Writes one frame or datagram; `Ok(false)` when it was dropped for want of a peer.
    fn write(&mut self, bytes: &[u8]) -> Result<bool, LinkError> {
        let url = &self.url;
        let io_err = |source: io::Error| LinkError::Io {
            url: url.to_string(),
            source,
        };
        let sent = match &mut self.transport {
            Transport::UdpIn { socket, peer } => match peer {
                Some(peer) => udp_send(socket, bytes, *peer).map_err(io_err)?,
                None => false,
            },
            Transport::UdpOut { socket, peer } => udp_send(socket, bytes, *peer).map_err(io_err)?,
            Transport::TcpOut { stream, .. } | Transport::TcpIn { stream, .. } => {
                match stream {
                    Some(s) => match s.write_all(bytes) {
                        Ok(()) => true,
                        Err(_) => {
                            // A half-written frame would corrupt the stream: start afresh.
                            *stream = None;
                            self.framer.end_of_packet();
                            false
                        }
                    },
                    None => false,
                }
            }
            Transport::Serial { port, .. } => match port {
                Some(p) => match p.write_all(bytes) {
                    Ok(()) => true,
                    Err(_) => {
                        *port = None;
                        false
                    }
                },
                None => false,
            },
        };
        if sent {
            self.bytes_out += bytes.len() as u64;
        }
        Ok(sent)
    }

    /// Waits at most `wait` for bytes and frames them; handles lost peers and re-connection.
    fn read_once(&mut self, wait: Duration) -> Result<(), LinkError> {
        let wait = wait.max(MIN_WAIT);
        let url = self.url.to_string();
        let io_err = |source: io::Error| LinkError::Io {
            url: url.clone(),
            source,
        };
        let buf = &mut self.read_buf;
        let outcome = match &mut self.transport {
            Transport::UdpIn { socket, peer } => {
                socket.set_read_timeout(Some(wait)).map_err(io_err)?;
                match socket.recv_from(buf) {
                    Ok((n, from)) => {
                        *peer = Some(from);
                        ReadOutcome::Data(n)
                    }
                    Err(e) if is_udp_transient(&e) => ReadOutcome::Nothing,
                    Err(e) => return Err(io_err(e)),
                }
            }
            Transport::UdpOut { socket, .. } => {
                socket.set_read_timeout(Some(wait)).map_err(io_err)?;
                match socket.recv_from(buf) {
                    Ok((n, _)) => ReadOutcome::Data(n),
                    Err(e) if is_udp_transient(&e) => ReadOutcome::Nothing,
                    Err(e) => return Err(io_err(e)),
                }
            }
            Transport::TcpOut {
                peer,
                stream,
                next_attempt,
            } => match stream {
                Some(s) => stream_read(s, buf, wait),
                None => {
                    retry(stream, next_attempt, wait, || connect(peer, wait));
                    ReadOutcome::Nothing
                }
            },
            Transport::TcpIn { listener, stream } => {
                // The newest client wins: one that re-connects replaces its stale connection.
                let mut replaced = false;
                loop {
                    match listener.accept() {
                        Ok((s, _)) => {
                            let ready = s.set_nonblocking(false).is_ok()
                                && s.set_nodelay(true).is_ok()
                                && s.set_write_timeout(Some(WRITE_TIMEOUT)).is_ok();
                            if ready {
                                *stream = Some(s);
                                replaced = true;
                            }
                        }
                        Err(e) if is_timeout(&e) => break,
                        // A client that gave up before we accepted it: look for the next.
                        Err(e) if e.kind() == ErrorKind::ConnectionAborted => {}
                        Err(e) => return Err(io_err(e)),
                    }
                }
                if replaced {
                    self.framer.end_of_packet();
                }
                match stream {
                    Some(s) => stream_read(s, buf, wait.min(ACCEPT_POLL)),
                    None => {
                        thread::sleep(wait.min(ACCEPT_POLL));
                        ReadOutcome::Nothing
                    }
                }
            }
            Transport::Serial {
                device,
                baud,
                port,
                next_attempt,
            } => match port {
                Some(p) => match p.set_timeout(wait) {
                    Ok(()) => match p.read(buf) {
                        Ok(0) => ReadOutcome::Lost,
                        Ok(n) => ReadOutcome::Data(n),
                        Err(e) if is_timeout(&e) => ReadOutcome::Nothing,
                        Err(_) => ReadOutcome::Lost,
                    },
                    Err(_) => ReadOutcome::Lost,
                },
                None => {
                    retry(port, next_attempt, wait, || open_serial(device, *baud).ok());
                    ReadOutcome::Nothing
                }
            },
        };
        match outcome {
            ReadOutcome::Data(n) => {
                let datagram = matches!(
                    self.transport,
                    Transport::UdpIn { .. } | Transport::UdpOut { .. }
                );
                let bytes = std::mem::take(&mut self.read_buf);
                for chunk in bytes[..n].chunks(Framer::PUSH_CHUNK) {
                    self.framer.push(chunk);
                    self.drain();
                }
                self.read_buf = bytes;
                if datagram {
                    self.framer.end_of_packet();
                    self.drain();
                }
            }
            ReadOutcome::Nothing => {}
            ReadOutcome::Lost => {
                match &mut self.transport {
                    Transport::TcpOut {
                        stream,
                        next_attempt,
                        ..
                    } => {
                        *stream = None;
                        // Re-connect right away once; further attempts are spaced.
                        *next_attempt = Instant::now();
                    }
                    Transport::TcpIn { stream, .. } => *stream = None,
                    Transport::Serial {
                        port, next_attempt, ..
                    } => {
                        *port = None;
                        *next_attempt = Instant::now() + RETRY;
                    }
                    Transport::UdpIn { .. } | Transport::UdpOut { .. } => {}
                }
                // The tail of the lost stream can never be completed.
                self.framer.end_of_packet();
                self.drain();
            }
        }
        Ok(())
    }

    fn drain(&mut self) {
        self.pending.extend(self.framer.by_ref());
    }
}

/// Re-opens `slot` if the next attempt is due, otherwise sleeps toward it (at most `wait`).
fn retry<T>(
    slot: &mut Option<T>,
    next_attempt: &mut Instant,
    wait: Duration,
    attempt: impl FnOnce() -> Option<T>,
) {
    let now = Instant::now();
    if now >= *next_attempt {
        *slot = attempt();
        *next_attempt = Instant::now() + RETRY;
    } else {
        thread::sleep(wait.min(*next_attempt - now));
    }
}

fn udp_send(socket: &UdpSocket, bytes: &[u8], peer: SocketAddr) -> io::Result<bool> {
    match socket.send_to(bytes, peer) {
        Ok(_) => Ok(true),
        Err(e) if is_udp_transient(&e) => Ok(false),
        Err(e) => Err(e),
    }
}

fn stream_read(stream: &mut TcpStream, buf: &mut [u8], wait: Duration) -> ReadOutcome {
    if stream.set_read_timeout(Some(wait.max(MIN_WAIT))).is_err() {
        return ReadOutcome::Lost;
    }
    match stream.read(buf) {
        Ok(0) => ReadOutcome::Lost,
        Ok(n) => ReadOutcome::Data(n),
        Err(e) if is_lost(&e) => ReadOutcome::Lost,
        Err(_) => ReadOutcome::Nothing,
    }
}
