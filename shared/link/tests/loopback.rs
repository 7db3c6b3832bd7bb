//! Links over real loopback sockets (and a pseudo-terminal for serial).

use std::net::{SocketAddr, UdpSocket};
use std::time::{Duration, Instant};

use terrain_link::dialect::{ATTITUDE_DATA, MavType};
use terrain_link::mavlink::{self, MavHeader};
use terrain_link::{Link, LinkUrl, Message, Received, onboard_heartbeat};

/// Generous: only a broken link takes this long, and the tests then fail rather than hang.
const PATIENCE: Duration = Duration::from_secs(10);
const STEP: Duration = Duration::from_millis(20);

fn url(text: &str) -> LinkUrl {
    text.parse().unwrap_or_else(|e| panic!("{e}"))
}

fn open(text: &str, system_id: u8, component_id: u8) -> Link {
    Link::open(&url(text), system_id, component_id).unwrap_or_else(|e| panic!("{e}"))
}

fn port(link: &Link) -> u16 {
    link.local_addr()
        .map(|a| a.port())
        .unwrap_or_else(|| panic!("{link:?} has no address"))
}

fn attitude(t: u32) -> Message {
    Message::ATTITUDE(ATTITUDE_DATA {
        time_boot_ms: t,
        roll: 0.125,
        ..Default::default()
    })
}

/// Receives until `pick` accepts a frame, giving up after `PATIENCE`.
fn wait_for(link: &mut Link, mut pick: impl FnMut(&Received) -> bool) -> Received {
    let start = Instant::now();
    while start.elapsed() < PATIENCE {
        match link.recv(STEP) {
            Ok(Some(r)) if pick(&r) => return r,
            Ok(_) => {}
            Err(e) => panic!("{e}"),
        }
    }
    panic!("{link:?}: nothing matching within {PATIENCE:?}");
}

fn is_heartbeat(r: &Received) -> bool {
    matches!(r.message, Message::HEARTBEAT(_))
}

#[test]
fn udpin_and_udpout_exchange_both_ways() {
    let mut server = open("udpin:127.0.0.1:0", 1, 1);
    // Nobody to answer yet: the send is dropped, not an error.
    server.send(&attitude(0)).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(server.counters().bytes_out, 0);

    let mut client = open(&format!("udpout:127.0.0.1:{}", port(&server)), 42, 191);
    client
        .send(&onboard_heartbeat())
        .unwrap_or_else(|e| panic!("{e}"));
    let got = wait_for(&mut server, is_heartbeat);
    assert_eq!(
        got.header,
        MavHeader {
            system_id: 42,
            component_id: 191,
            sequence: 0
        }
    );
    let Message::HEARTBEAT(h) = got.message else {
        unreachable!()
    };
    assert_eq!(h.mavtype, MavType::MAV_TYPE_ONBOARD_CONTROLLER);

    // The server answers the last sender.
    server.send(&attitude(77)).unwrap_or_else(|e| panic!("{e}"));
    let got = wait_for(&mut client, |r| matches!(r.message, Message::ATTITUDE(_)));
    assert_eq!(got.message, attitude(77));
    assert_eq!((got.header.system_id, got.header.component_id), (1, 1));
    assert!(server.counters().bytes_out > 0);
    assert_eq!(client.counters().frames, 1);
}

#[test]
fn udpin_answers_the_last_sender() {
    let mut server = open("udpin:127.0.0.1:0", 1, 1);
    let peer = format!("udpout:127.0.0.1:{}", port(&server));
    let (mut a, mut b) = (open(&peer, 50, 1), open(&peer, 60, 1));
    a.send(&attitude(1)).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(wait_for(&mut server, |_| true).header.system_id, 50);
    b.send(&attitude(2)).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(wait_for(&mut server, |_| true).header.system_id, 60);
    server.send(&attitude(3)).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(wait_for(&mut b, |_| true).message, attitude(3));
    assert!(a.recv(STEP).unwrap_or_else(|e| panic!("{e}")).is_none());
}

#[test]
fn sequence_numbers_wrap() {
    let mut server = open("udpin:127.0.0.1:0", 1, 1);
    let mut client = open(&format!("udpout:127.0.0.1:{}", port(&server)), 2, 1);
    let mut sequences = Vec::new();
    for t in 0..300u32 {
        client.send(&attitude(t)).unwrap_or_else(|e| panic!("{e}"));
        // Lock-step so no datagram is lost to a full socket buffer.
        let got = wait_for(&mut server, |_| true);
        assert_eq!(got.message, attitude(t));
        sequences.push(got.header.sequence);
    }
    let want: Vec<u8> = (0..300u32).map(|i| (i % 256) as u8).collect();
    assert_eq!(sequences, want);
}

#[test]
fn tcpout_reconnects_after_the_tcpin_peer_restarts() {
    let mut server = open("tcpin:127.0.0.1:0", 1, 1);
    let port = port(&server);
    let mut client = open(&format!("tcpout:127.0.0.1:{port}"), 7, 2);
    client
        .send(&onboard_heartbeat())
        .unwrap_or_else(|e| panic!("{e}"));
    // The server accepts on its first recv; the client sent before: keep sending until heard.
    let start = Instant::now();
    let got = loop {
        assert!(start.elapsed() < PATIENCE, "server never heard the client");
        if let Some(r) = server.recv(STEP).unwrap_or_else(|e| panic!("{e}")) {
            break r;
        }
        client
            .send(&onboard_heartbeat())
            .unwrap_or_else(|e| panic!("{e}"));
    };
    assert_eq!((got.header.system_id, got.header.component_id), (7, 2));
    server.send(&attitude(1)).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(wait_for(&mut client, |_| true).message, attitude(1));

    // The peer goes away: the client keeps going, recv returns Ok(None), sends are dropped.
    drop(server);
    for _ in 0..5 {
        client.send(&attitude(2)).unwrap_or_else(|e| panic!("{e}"));
        assert!(
            client
                .recv(STEP)
                .unwrap_or_else(|e| panic!("{e}"))
                .is_none()
        );
    }

    // It comes back on the same port: the client re-connects by itself.
    let mut server = open(&format!("tcpin:127.0.0.1:{port}"), 1, 1);
    let start = Instant::now();
    let got = loop {
        assert!(start.elapsed() < PATIENCE, "client never re-connected");
        client.send(&attitude(3)).unwrap_or_else(|e| panic!("{e}"));
        client.recv(STEP).unwrap_or_else(|e| panic!("{e}"));
        if let Some(r) = server.recv(STEP).unwrap_or_else(|e| panic!("{e}")) {
            break r;
        }
    };
    assert_eq!(got.message, attitude(3));
    server.send(&attitude(4)).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(
        wait_for(&mut client, |r| r.message == attitude(4))
            .header
            .system_id,
        1
    );
}

#[test]
fn tcpin_serves_the_newest_client() {
    let mut server = open("tcpin:127.0.0.1:0", 1, 1);
    let port = port(&server);
    let mut first = open(&format!("tcpout:127.0.0.1:{port}"), 10, 1);
    first.send(&attitude(10)).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(wait_for(&mut server, |_| true).header.system_id, 10);

    let mut second = open(&format!("tcpout:127.0.0.1:{port}"), 20, 1);
    let start = Instant::now();
    loop {
        assert!(start.elapsed() < PATIENCE, "second client never heard");
        second.send(&attitude(20)).unwrap_or_else(|e| panic!("{e}"));
        match server.recv(STEP).unwrap_or_else(|e| panic!("{e}")) {
            Some(r) if r.header.system_id == 20 => break,
            _ => {}
        }
    }
    server.send(&attitude(21)).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(wait_for(&mut second, |_| true).message, attitude(21));
}

/// A MAVLink 2 frame as a foreign sender would write it.
fn foreign_frame(header: MavHeader, message: &Message) -> Vec<u8> {
    let mut bytes = Vec::new();
    mavlink::write_v2_msg(&mut bytes, header, message).unwrap_or_else(|e| panic!("{e}"));
    bytes
}

#[test]
fn garbage_and_broken_frames_on_a_socket_are_counted() {
    let mut link = open("udpin:127.0.0.1:0", 1, 1);
    let to: SocketAddr = ([127, 0, 0, 1], port(&link)).into();
    let peer = UdpSocket::bind("127.0.0.1:0").unwrap_or_else(|e| panic!("{e}"));
    let header = MavHeader {
        system_id: 9,
        component_id: 1,
        sequence: 99,
    };
    let good = foreign_frame(header, &attitude(5));
    let mut bad_crc = good.clone();
    let last = bad_crc.len() - 1;
    bad_crc[last] ^= 0x5A;
    // MAVLink 2 with id 0xFFFFFF, which no dialect defines.
    let unknown = [0xFD, 2, 0, 0, 0, 9, 1, 0xFF, 0xFF, 0xFF, 1, 2, 0x12, 0x34];
    let noise = [0x00, 0x13, 0xFE, 0x37, 0xFD, 0x99, 0x42];

    let mut datagram = noise.to_vec();
    datagram.extend_from_slice(&bad_crc);
    datagram.extend_from_slice(&good);
    for bytes in [&datagram[..], &unknown[..], &good[..]] {
        peer.send_to(bytes, to).unwrap_or_else(|e| panic!("{e}"));
    }
    for _ in 0..2 {
        let got = wait_for(&mut link, |_| true);
        assert_eq!(got.header, header);
        assert_eq!(got.message, attitude(5));
    }
    let c = link.counters();
    assert_eq!(c.frames, 2);
    assert_eq!(c.crc_errors, 1);
    assert_eq!(c.unknown_messages, 1);
    assert_eq!(c.garbage_bytes, (noise.len() + bad_crc.len()) as u64);
    assert_eq!(
        c.bytes_in,
        (datagram.len() + unknown.len() + good.len()) as u64
    );
}

#[test]
fn send_raw_injects_bytes_as_they_are() {
    let mut server = open("udpin:127.0.0.1:0", 1, 1);
    let mut client = open(&format!("udpout:127.0.0.1:{}", port(&server)), 3, 1);
    client
        .send_raw(&[0xAA; 16])
        .unwrap_or_else(|e| panic!("{e}"));
    client.send(&attitude(6)).unwrap_or_else(|e| panic!("{e}"));
    let got = wait_for(&mut server, |_| true);
    // The raw bytes did not use up a sequence number.
    assert_eq!((got.header.sequence, got.message), (0, attitude(6)));
    assert_eq!(server.counters().garbage_bytes, 16);
    assert_eq!(
        client.counters().bytes_out,
        16 + foreign_frame(got.header, &attitude(6)).len() as u64
    );
}

#[test]
fn recv_with_nothing_to_read_returns_none() {
    let mut link = open("udpin:127.0.0.1:0", 1, 1);
    assert!(
        link.recv(Duration::ZERO)
            .unwrap_or_else(|e| panic!("{e}"))
            .is_none()
    );
    assert!(link.recv(STEP).unwrap_or_else(|e| panic!("{e}")).is_none());
}

#[test]
fn opening_reports_the_url() {
    let taken = open("udpin:127.0.0.1:0", 1, 1);
    let text = format!("udpin:127.0.0.1:{}", port(&taken));
    let e = Link::open(&url(&text), 1, 1).map(|_| ()).err();
    let e = e.unwrap_or_else(|| panic!("second bind of {text} succeeded"));
    assert!(e.to_string().contains(&text), "{e}");
    let e = Link::open(&url("serial:/nonexistent/tty:57600"), 1, 1).err();
    let e = e.unwrap_or_else(|| panic!("opened a missing serial device"));
    assert!(
        e.to_string().contains("serial:/nonexistent/tty:57600"),
        "{e}"
    );
}

#[cfg(unix)]
#[test]
fn serial_link_over_a_pseudo_terminal() {
    use std::io::{Read, Write};
    let (mut master, slave) = serialport::TTYPort::pair().unwrap_or_else(|e| panic!("{e}"));
    let path = serialport::SerialPort::name(&slave).unwrap_or_else(|| panic!("pty has no name"));
    let mut link = open(&format!("serial:{path}:115200"), 1, 191);
    let header = MavHeader {
        system_id: 1,
        component_id: 1,
        sequence: 5,
    };
    master
        .write_all(&foreign_frame(header, &attitude(8)))
        .unwrap_or_else(|e| panic!("{e}"));
    let got = wait_for(&mut link, |_| true);
    assert_eq!((got.header, got.message), (header, attitude(8)));

    link.send(&onboard_heartbeat())
        .unwrap_or_else(|e| panic!("{e}"));
    serialport::SerialPort::set_timeout(&mut master, PATIENCE).unwrap_or_else(|e| panic!("{e}"));
    let mut framer = terrain_link::Framer::new();
    let mut buf = [0u8; 64];
    let start = Instant::now();
    let got = loop {
        assert!(
            start.elapsed() < PATIENCE,
            "nothing came out of the serial link"
        );
        let n = master.read(&mut buf).unwrap_or_else(|e| panic!("{e}"));
        framer.push(&buf[..n]);
        if let Some(r) = framer.next() {
            break r;
        }
    };
    assert_eq!(got.message, onboard_heartbeat());
    assert_eq!(got.header.component_id, 191);

    // The device goes away (a USB adapter unplugged): not an error, the link keeps trying.
    drop(slave);
    drop(master);
    for _ in 0..5 {
        assert!(link.recv(STEP).unwrap_or_else(|e| panic!("{e}")).is_none());
        link.send(&onboard_heartbeat())
            .unwrap_or_else(|e| panic!("{e}"));
    }
}
