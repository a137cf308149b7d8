//! A loopback HTTP/1.1 server for the load clients' tests.
use std::io::{Read, Write};
use std::net::SocketAddr;

/// A loopback HTTP/1.1 server that answers each request (head plus a body of `content-length`) with
/// `status`, split over two writes to exercise partial reads.
pub fn serve(status: u16) -> SocketAddr {
    serve_after(status, std::time::Duration::ZERO)
}

/// [`serve`], each answer `delay` after its request arrived whole (a busy server, one request at a time per
/// connection).
pub fn serve_after(status: u16, delay: std::time::Duration) -> SocketAddr {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap();
    std::thread::spawn(move || {
        for stream in listener.incoming() {
            let mut stream = stream.unwrap();
            // Without it the body waits on the client's delayed ACK (Nagle), 40 ms a response.
            stream.set_nodelay(true).unwrap();
            std::thread::spawn(move || {
                let mut buf = Vec::new();
                let mut chunk = [0u8; 1024];
                loop {
                    let mut headers = [httparse::EMPTY_HEADER; 16];
                    let mut req = httparse::Request::new(&mut headers);
                    if let Ok(httparse::Status::Complete(head)) = req.parse(&buf) {
                        let len: usize = req
                            .headers
                            .iter()
                            .find(|h| h.name == "content-length")
                            .map(|h| std::str::from_utf8(h.value).unwrap().parse().unwrap())
                            .unwrap_or(0);
                        if buf.len() >= head + len {
                            buf.drain(..head + len);
                            std::thread::sleep(delay);
                            let body = "{\"ok\":true}";
                            let head = format!(
                                "HTTP/1.1 {status} X\r\ncontent-length: {}\r\n\r\n",
                                body.len()
                            );
                            stream.write_all(head.as_bytes()).unwrap();
                            stream.write_all(body.as_bytes()).unwrap();
                            continue;
                        }
                    }
                    match stream.read(&mut chunk) {
                        Ok(0) | Err(_) => return,
                        Ok(n) => buf.extend_from_slice(&chunk[..n]),
                    }
                }
            });
        }
    });
    addr
}
